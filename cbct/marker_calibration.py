"""Geometry calibration from a marker-phantom scan: each view's actual pose from its own image.

The robots put the source and detector only roughly where they were sent (Table 5-1's case 6:
errors of 1.8 mm and 1.2 deg); a scan of a phantom of steel balls at known positions
(:func:`phantoms.marker_phantom`) measures where they really were, view by view, as clinical
C-arm and CBCT systems do once per trajectory:

1. **Find the balls** (:func:`detect_markers`).  The nominal geometry predicts where each ball's
   shadow falls; the shadows are segmented (threshold of the top-hat-filtered image, connected
   components), matched to the predictions by an assignment after a 2D affine alignment (so
   pose errors of several pixels do not confuse neighbours), and each matched ball gets a
   sub-pixel centre: the intensity-weighted centroid over an elliptical window, after a local
   background plane fitted on a ring around it, re-centred until it stops moving.  Balls whose
   window another ball's predicted shadow may reach (overlaps included), blobs whose integral
   is not one ball's, and windows cut by the detector edge are skipped.  Point-sampling a
   shadow a few pixels wide biases its centroid by a few hundredths of a pixel, depending on
   where the centre falls in its pixel; :func:`centroid_bias` simulates that bias exactly
   with the current pose estimate and the fit is repeated without it.  Finally
   :func:`fit_centres` fits each ball's exact shadow (chords at the pixel centres, with the
   current pose estimate) to its window, which weights the informative edge pixels and
   roughly halves the centroid's noise, and the poses are fitted once more.
2. **Projection matrix by DLT** (:func:`dlt_matrices`): the normalised direct linear transform
   of the 3D-2D pairs, 11 degrees of freedom per view.
3. **Pose by Levenberg-Marquardt** with the known detector intrinsics (pixel pitch, shape,
   square axes): 9 parameters per view -- source position, detector centre, detector
   orientation (a rotation vector) -- started from the DLT matrix's decomposition and fitted
   to the ball centres in pixels (:func:`calibrate_from_markers`).

The result is a :class:`cbct.Geometry` of the actual poses and each view's RMS reprojection
error (pixels).  Units: mm, rad; image positions in pixel indices ``(i, j)`` = (column, row).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Geometry, _check_geometry

__all__ = ["MarkerDetections", "MarkerCalibration", "project_points", "detect_markers", "dlt_matrices",
           "calibrate_from_markers", "pose_errors", "centroid_bias", "fit_centres"]


def project_points(geometry: Geometry, points_mm) -> np.ndarray:
    """Pixel indices ``(n_views, n_points, 2)`` as ``(i, j)`` of world points ``(n_points, 3)``."""
    geometry = _check_geometry(geometry)
    X = np.asarray(points_mm, dtype=np.float64)
    P = geometry.to_matrices()
    h = np.einsum("nij,pj->npi", P[:, :, :3], X) + P[:, None, :, 3]
    return h[..., :2] / h[..., 2:3]


@dataclass(frozen=True, eq=False)
class MarkerDetections:
    """Ball centres found in each projection.

    Attributes
    ----------
    centres_px : (n_views, n_balls, 2) sub-pixel ``(i, j)`` (column, row) of each ball's shadow,
        NaN where the ball was not used.
    valid : (n_views, n_balls) bool, the balls used.
    integrals : (n_views, n_balls) background-subtracted sum of the ball's window over the
        expected sum for one ball (about 1 for a clean single ball; NaN where not measured).
    window_centre : (n_views, n_balls, 2) integer ``(i, j)`` centre of each ball's window.
    half_size : (n_views, 2) half width and half height of the windows (pixels).
    radii_px : (n_views, n_balls, 2) the shadows' predicted radii along ``i`` and ``j`` (pixels).
    """

    centres_px: np.ndarray
    valid: np.ndarray
    integrals: np.ndarray
    window_centre: np.ndarray | None = None
    half_size: np.ndarray | None = None
    radii_px: np.ndarray | None = None

    @property
    def n_used(self) -> np.ndarray:
        return self.valid.sum(axis=1)


@dataclass(frozen=True, eq=False)
class MarkerCalibration:
    """Result of :func:`calibrate_from_markers`.

    Attributes
    ----------
    geometry : the calibrated views (:class:`cbct.Geometry`, pitch and shape of the nominal one).
    reprojection_error_px : (n_views,) RMS distance (pixels) between the found ball centres and
        the calibrated geometry's projections of the balls.
    dlt_reprojection_error_px : (n_views,) the same for the DLT matrices (11 free parameters).
    detections : the :class:`MarkerDetections` the fit used.
    """

    geometry: Geometry
    reprojection_error_px: np.ndarray
    dlt_reprojection_error_px: np.ndarray
    detections: MarkerDetections

    @property
    def matrices(self) -> np.ndarray:
        return self.geometry.to_matrices()


# -- detection ---------------------------------------------------------------------------------

def _ball_table(markers):
    centres = np.asarray(getattr(markers, "centres_mm", None), dtype=np.float64)
    radii = np.asarray(getattr(markers, "radii_mm", None), dtype=np.float64)
    densities = np.asarray(getattr(markers, "densities", None), dtype=np.float64)
    if centres.ndim != 2 or centres.shape[1] != 3 or radii.shape != centres.shape[:1]:
        raise ValueError("markers: expected a phantoms.MarkerPhantom (centres_mm, radii_mm, densities)")
    return centres, radii, densities


def _windows(image, ci, cj, hi, hj):
    """Windows ``(n, 2 hj + 1, 2 hi + 1)`` of ``image`` around integer centres (columns ci, rows cj)."""
    dj = np.arange(-hj, hj + 1)
    di = np.arange(-hi, hi + 1)
    rows = cj[:, None, None] + dj[None, :, None]
    cols = ci[:, None, None] + di[None, None, :]
    rows, cols = np.broadcast_arrays(rows, cols)
    return image[rows, cols], rows.astype(np.float64), cols.astype(np.float64)


def detect_markers(projections, nominal: Geometry, markers, *, threshold: float = 0.3, margin_mm: float = 1.0,
                   max_shift_px: float | None = None) -> MarkerDetections:
    """Sub-pixel centres of the balls' shadows in every projection, matched to the balls.

    Parameters
    ----------
    projections : (n_views, nv, nu) line integrals of a marker-phantom scan (attenuation x mm).
    nominal : the geometry the scan was meant to have (predicts where each ball falls).
    markers : the :class:`phantoms.MarkerPhantom` scanned (ball centres in the world frame).
    threshold : segmentation level as a fraction of a ball's peak line integral (0 < t < 1).
    margin_mm : extra gap (mm on the detector) a ball's window must keep from every other ball's
        predicted shadow, or the ball is skipped (covers the prediction's error after the
        affine alignment).
    max_shift_px : largest accepted distance (pixels) between a ball's shifted prediction and its
        blob in the first matching round (default: half the median spacing of the predicted
        shadows, at least 8 pixels); later rounds, after a 2D affine alignment, accept 3 and
        then 2 pixels.

    Loops over views; the work inside a view is vectorised over pixels and balls.
    """
    from scipy import ndimage
    from scipy.optimize import linear_sum_assignment

    nominal = _check_geometry(nominal)
    centres, radii, densities = _ball_table(markers)
    proj = np.asarray(projections)
    if proj.shape != (nominal.n_views, *nominal.shape):
        raise ValueError(f"projections: expected shape {(nominal.n_views, *nominal.shape)} (n_views, nv, nu), got {proj.shape}")
    if not (0 < threshold < 1):
        raise ValueError(f"threshold: expected a fraction between 0 and 1, got {threshold!r}")
    if not (np.isfinite(margin_mm) and margin_mm >= 0):
        raise ValueError(f"margin_mm: expected a non-negative number, got {margin_mm!r}")
    n_views, (nv, nu), n_balls = nominal.n_views, nominal.shape, centres.shape[0]
    pitch = nominal.pixel_pitch_mm  # (n, 2): du, dv
    predicted = project_points(nominal, centres)  # (n, b, 2)
    # magnification of each ball: detector distance over the ball's depth along the normal
    depth = np.einsum("npk,nk->np", centres[None] - nominal.source[:, None], nominal.normal)
    magnification = nominal.source_to_detector_mm[:, None] / depth
    shadow_mm = radii[None] * magnification  # shadow radius on the detector (mm)
    peak = 2 * radii * densities
    # expected window sum of one ball: mu V M^2 / (du dv) (the detector integral of its shadow)
    expected_sum = densities[None] * (4 / 3) * np.pi * radii[None] ** 3 * magnification**2 / np.prod(pitch, axis=1)[:, None]

    out = np.full((n_views, n_balls, 2), np.nan)
    valid = np.zeros((n_views, n_balls), dtype=bool)
    integrals = np.full((n_views, n_balls), np.nan)
    window_centre = np.zeros((n_views, n_balls, 2), dtype=np.int64)
    half_size = np.zeros((n_views, 2), dtype=np.int64)
    for k in range(n_views):  # views: few; everything inside is vectorised
        du, dv = pitch[k]
        img = np.asarray(proj[k], dtype=np.float64)
        rad_i = shadow_mm[k] / du
        rad_j = shadow_mm[k] / dv
        # top-hat: remove everything wider than a ball (holder, object) before thresholding
        foot = (2 * int(np.ceil(rad_j.max())) + 5, 2 * int(np.ceil(rad_i.max())) + 5)
        background = ndimage.grey_opening(img, size=foot, mode="nearest")
        top = img - background
        labels, n_blobs = ndimage.label(top > threshold * peak.min())
        if n_blobs == 0:
            continue
        idx = np.arange(1, n_blobs + 1)
        sizes = ndimage.sum_labels(np.ones_like(top), labels, idx)
        keep = sizes >= 0.2 * np.pi * rad_i.min() * rad_j.min()  # drop noise specks
        if not keep.any():
            continue
        blob = np.array(ndimage.center_of_mass(np.clip(top, 0, None), labels, idx[keep]))[:, ::-1]  # (i, j)
        pred = predicted[k]
        # align the predictions to the blobs: a shift, then an affine map, each followed by an assignment
        dist = np.linalg.norm(pred[:, None] - blob[None], axis=2)
        shift = np.median(blob[np.argmin(dist, axis=1)] - pred, axis=0)
        aligned = pred + shift
        pix_spacing = np.linalg.norm(pred[:, None] - pred[None], axis=2)
        np.fill_diagonal(pix_spacing, np.inf)
        coarse = max_shift_px if max_shift_px is not None else max(8.0, 0.5 * float(np.median(pix_spacing.min(axis=1))))
        for tol in (coarse, 3.0, 2.0):  # after the affine map the predictions are within a pixel or so
            dist = np.linalg.norm(aligned[:, None] - blob[None], axis=2)
            rows, cols = linear_sum_assignment(np.minimum(dist, 1e6))
            ok = dist[rows, cols] < tol
            rows, cols = rows[ok], cols[ok]
            if rows.size < 6:
                break
            A = np.concatenate([pred[rows], np.ones((rows.size, 1))], axis=1)
            affine, *_ = np.linalg.lstsq(A, blob[cols], rcond=None)
            aligned = np.concatenate([pred, np.ones((n_balls, 1))], axis=1) @ affine
        if rows.size < 6:
            continue
        # a blob holds two balls if another aligned prediction falls within two shadow radii of it
        rho = np.hypot((aligned[:, None, 0] - blob[None, :, 0]) / rad_i[:, None],
                       (aligned[:, None, 1] - blob[None, :, 1]) / rad_j[:, None])
        claims = (rho < 2.0).sum(axis=0)
        hi = int(np.ceil(rad_i.max() * 1.6 + 3))
        hj = int(np.ceil(rad_j.max() * 1.6 + 3))
        # isolated: no other shadow (grown by the margin) reaches into this ball's window
        gap_i = np.abs(aligned[:, None, 0] - aligned[None, :, 0]) - hi - rad_i[None] - margin_mm / du
        gap_j = np.abs(aligned[:, None, 1] - aligned[None, :, 1]) - hj - rad_j[None] - margin_mm / dv
        clear = (gap_i > 0) | (gap_j > 0)
        np.fill_diagonal(clear, True)
        isolated = clear.all(axis=1)
        use = isolated[rows] & (claims[cols] == 1)
        rows, cols = rows[use], cols[use]
        start = blob[cols]
        ci, cj = np.rint(start[:, 0]).astype(int), np.rint(start[:, 1]).astype(int)
        inside = (ci - hi >= 0) & (ci + hi < nu) & (cj - hj >= 0) & (cj + hj < nv)
        rows, ci, cj, start = rows[inside], ci[inside], cj[inside], start[inside]
        if rows.size < 6:
            continue
        win, wr, wc = _windows(img, ci, cj, hi, hj)
        ri, rj = rad_i[rows][:, None, None], rad_j[rows][:, None, None]
        # local background: a plane fitted on a ring 1.3 to 1.6 shadow radii from the blob centre
        rho = np.sqrt(((wc - start[:, 0, None, None]) / ri) ** 2 + ((wr - start[:, 1, None, None]) / rj) ** 2)
        ring = ((rho > 1.3) & (rho < 1.6 + 2.0 / np.minimum(ri, rj))).astype(np.float64)
        basis = np.stack([np.ones_like(win), wc - ci[:, None, None], wr - cj[:, None, None]], axis=-1)
        normal_m = np.einsum("nabk,nabl,nab->nkl", basis, basis, ring) + 1e-9 * np.eye(3)
        rhs = np.einsum("nabk,nab,nab->nk", basis, win, ring)
        coef = np.linalg.solve(normal_m, rhs[..., None])[..., 0]
        signal = win - np.einsum("nabk,nk->nab", basis, coef)
        centre, total = _window_centroid(signal, wc, wr, start, ri, rj)
        ratio = total / expected_sum[k, rows]
        single = (ratio > 0.75) & (ratio < 1.25) & np.all(np.isfinite(centre), axis=1)
        out[k, rows[single]] = centre[single]
        valid[k, rows[single]] = True
        integrals[k, rows] = ratio
        window_centre[k, rows] = np.stack([ci, cj], axis=1)
        half_size[k] = (hi, hj)
    radii_px = np.stack([shadow_mm / pitch[:, 0:1], shadow_mm / pitch[:, 1:2]], axis=2)
    return MarkerDetections(out, valid, integrals, window_centre, half_size, radii_px)


def _window_centroid(signal, wc, wr, start, ri, rj):
    """Intensity-weighted centroids ``(n, 2)`` of background-free windows ``(n, h, w)`` over an
    ellipse of the shadow's radii plus 0.75 pixel, re-centred until it settles; and the sums."""
    centre = np.array(start, dtype=np.float64)
    for _ in range(8):
        rho = np.sqrt(((wc - centre[:, 0, None, None]) / ri) ** 2 + ((wr - centre[:, 1, None, None]) / rj) ** 2)
        w = signal * (rho <= 1.0 + 0.75 / np.minimum(ri, rj))
        total = w.sum(axis=(1, 2))
        new = np.stack([(w * wc).sum(axis=(1, 2)), (w * wr).sum(axis=(1, 2))], axis=1) / total[:, None]
        moved = np.abs(new - centre).max() if new.size else 0.0
        centre = new
        if moved < 1e-5:
            break
    return centre, total


def _model_windows(geometry: Geometry, k: int, centres, radii, ci, cj, hi, hj):
    """Exact chord lengths of each ball (``centres`` (n, 3), ``radii`` (n,)) at the pixels of its
    window in view ``k`` (unit density), with the window's column and row indices."""
    nv, nu = geometry.shape
    rows = cj[:, None, None] + np.arange(-hj, hj + 1)[None, :, None]
    cols = ci[:, None, None] + np.arange(-hi, hi + 1)[None, None, :]
    rows, cols = np.broadcast_arrays(rows.astype(np.float64), cols.astype(np.float64))
    pixel = (geometry.detector[k] + (cols - (nu - 1) / 2.0)[..., None] * geometry.u[k]
             + (rows - (nv - 1) / 2.0)[..., None] * geometry.v[k])
    ray = pixel - geometry.source[k]
    ray /= np.linalg.norm(ray, axis=-1)[..., None]
    to_centre = centres[:, None, None, :] - geometry.source[k]
    along = np.einsum("nabk,nabk->nab", ray, to_centre)
    dist2 = np.einsum("nabk,nabk->nab", to_centre, to_centre) - along**2
    return 2.0 * np.sqrt(np.clip(radii[:, None, None] ** 2 - dist2, 0.0, None)), rows, cols


def _detected_windows(detections: "MarkerDetections", n_views: int):
    """For each view with a detected ball: the view ``k``, the balls ``b`` detected in it, their
    windows' centre columns and rows ``ci, cj`` (pixels), the view's window half sizes ``hi, hj``
    and the balls' shadow radii ``ri, rj`` (pixels, shaped ``(len(b), 1, 1)`` for the windows)."""
    for k in range(n_views):
        b = np.flatnonzero(detections.valid[k])
        if b.size == 0:
            continue
        ci, cj = detections.window_centre[k, b, 0], detections.window_centre[k, b, 1]
        hi, hj = (int(x) for x in detections.half_size[k])
        ri = detections.radii_px[k, b, 0][:, None, None]
        rj = detections.radii_px[k, b, 1][:, None, None]
        yield k, b, ci, cj, hi, hj, ri, rj


def centroid_bias(geometry: Geometry, markers, detections: "MarkerDetections") -> np.ndarray:
    """``(n_views, n_balls, 2)``: what :func:`detect_markers`' centroid gives minus the exact
    projection of the ball's centre, for shadows simulated exactly (chords at the pixel centres)
    with ``geometry`` -- the bias of point-sampling a shadow a few pixels wide, which depends on
    where the centre falls within its pixel (a few hundredths of a pixel for 2 mm balls at the
    dissertation's 0.388 x 0.776 mm pitch).  NaN where the ball was not used."""
    centres, radii, _ = _ball_table(markers)
    bias = np.full(detections.centres_px.shape, np.nan)
    exact = project_points(geometry, centres)
    for k, b, ci, cj, hi, hj, ri, rj in _detected_windows(detections, geometry.n_views):
        model, wr, wc = _model_windows(geometry, k, centres[b], radii[b], ci, cj, hi, hj)
        found, _ = _window_centroid(model, wc, wr, exact[k, b], ri, rj)
        bias[k, b] = found - exact[k, b]
    return bias


def fit_centres(projections, geometry: Geometry, markers, detections: "MarkerDetections", *, iterations: int = 4) -> np.ndarray:
    """Ball centres ``(n_views, n_balls, 2)`` by fitting each ball's exact shadow to its window.

    The model of a window is ``mu * chord(ball moved by (a, b) pixels along u and v) + plane``:
    the ball's chord lengths at the pixel centres as :func:`centroid_bias` computes them with
    ``geometry`` (the current estimate), its attenuation ``mu`` and a background plane.  For
    fixed ``(a, b)`` the model is linear in the other four; a Gauss-Newton step on ``(a, b)``
    from forward differences of the chords makes the whole step one 6 x 6 linear least-squares
    problem per ball, batched over the balls.  The centre is then the exact projection of the
    moved ball.  Unlike a centroid, the fit weights the pixels by how much they tell about the
    position (the shadow's edges), so it is less noisy; it has no sampling bias.
    """
    centres, radii, _ = _ball_table(markers)
    proj = np.asarray(projections)
    out = np.full(detections.centres_px.shape, np.nan)
    uh = geometry.u / np.linalg.norm(geometry.u, axis=1)[:, None]
    vh = geometry.v / np.linalg.norm(geometry.v, axis=1)[:, None]
    depth = np.einsum("npk,nk->np", centres[None] - geometry.source[:, None], geometry.normal)
    # world shift of a ball that moves its shadow by one pixel along u / v
    per_px = depth / geometry.source_to_detector_mm[:, None]
    pitch = geometry.pixel_pitch_mm
    h = 0.05
    for k, b, ci, cj, hi, hj, ri, rj in _detected_windows(detections, geometry.n_views):
        win, wr, wc = _windows(np.asarray(proj[k], dtype=np.float64), ci, cj, hi, hj)
        step_u = (per_px[k, b] * pitch[k, 0])[:, None] * uh[k]
        step_v = (per_px[k, b] * pitch[k, 1])[:, None] * vh[k]
        ab = np.zeros((b.size, 2))
        for _ in range(iterations):
            moved = centres[b] + ab[:, 0:1] * step_u + ab[:, 1:2] * step_v
            m0, _, _ = _model_windows(geometry, k, moved, radii[b], ci, cj, hi, hj)
            ma, _, _ = _model_windows(geometry, k, moved + h * step_u, radii[b], ci, cj, hi, hj)
            mb, _, _ = _model_windows(geometry, k, moved + h * step_v, radii[b], ci, cj, hi, hj)
            centre = project_points(geometry[k], moved)[0]
            rho = np.sqrt(((wc - centre[:, 0, None, None]) / ri) ** 2 + ((wr - centre[:, 1, None, None]) / rj) ** 2)
            use = (rho < 1.6).astype(np.float64)  # (weighting by exp(-p), the photon noise's inverse variance, did not help)
            basis = np.stack([m0, (ma - m0) / h, (mb - m0) / h, np.ones_like(m0), wc - ci[:, None, None],
                              wr - cj[:, None, None]], axis=-1)
            normal_m = np.einsum("nabk,nabl,nab->nkl", basis, basis, use) + 1e-12 * np.eye(6)
            rhs = np.einsum("nabk,nab,nab->nk", basis, win, use)
            coef = np.linalg.solve(normal_m, rhs[..., None])[..., 0]
            step = coef[:, 1:3] / coef[:, 0:1]
            ab += np.clip(step, -0.5, 0.5)
        moved = centres[b] + ab[:, 0:1] * step_u + ab[:, 1:2] * step_v
        out[k, b] = project_points(geometry[k], moved)[0]
    return out


# -- projection matrices -----------------------------------------------------------------------

def _normaliser(points):
    """Similarity transform (as a matrix) taking points to zero mean and RMS norm sqrt(dim)."""
    mean = points.mean(axis=0)
    scale = np.sqrt(points.shape[1]) / np.sqrt(((points - mean) ** 2).sum(axis=1).mean())
    T = np.eye(points.shape[1] + 1)
    T[:-1, :-1] *= scale
    T[:-1, -1] = -scale * mean
    return T


def dlt_matrices(points_mm, centres_px, valid) -> np.ndarray:
    """3x4 projection matrices ``(n_views, 3, 4)`` by the normalised DLT (Hartley & Zisserman).

    ``points_mm`` (n_points, 3) world points; ``centres_px`` (n_views, n_points, 2) their images
    ``(i, j)``; ``valid`` (n_views, n_points) which pairs to use (at least 6, not coplanar).
    """
    X = np.asarray(points_mm, dtype=np.float64)
    x = np.asarray(centres_px, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    out = np.empty((x.shape[0], 3, 4))
    for k in range(x.shape[0]):
        m = valid[k]
        if m.sum() < 6:
            raise ValueError(f"markers: view {k} has {int(m.sum())} usable balls; a projection matrix needs at least 6")
        T3, T2 = _normaliser(X[m]), _normaliser(x[k, m])
        Xh = np.concatenate([X[m], np.ones((m.sum(), 1))], axis=1) @ T3.T
        xh = np.concatenate([x[k, m], np.ones((m.sum(), 1))], axis=1) @ T2.T
        zero = np.zeros_like(Xh)
        A = np.concatenate([np.concatenate([Xh, zero, -xh[:, 0:1] * Xh], axis=1),
                            np.concatenate([zero, Xh, -xh[:, 1:2] * Xh], axis=1)])
        _, _, vt = np.linalg.svd(A)
        P = np.linalg.inv(T2) @ vt[-1].reshape(3, 4) @ T3
        out[k] = P / np.linalg.norm(P[2, :3])
    return out


def _reproject(P, X):
    h = np.einsum("nij,pj->npi", P[:, :, :3], X) + P[:, None, :, 3]
    return h[..., :2] / h[..., 2:3]


def _rotvec_matrix(w):
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        return np.eye(3) + K
    k = w / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _view_pixels(params, frame0, X, pitch, shape):
    """Pixel ``(i, j)`` of points ``X`` for pose ``params`` = source, detector centre, rotation vector."""
    s, d, w = params[:3], params[3:6], params[6:9]
    F = _rotvec_matrix(w) @ frame0  # columns: unit u, unit v, normal
    ray = X - s
    t = ((d - s) @ F[:, 2]) / (ray @ F[:, 2])
    hit = s + t[:, None] * ray - d
    nv, nu = shape
    return np.stack([hit @ F[:, 0] / pitch[0] + (nu - 1) / 2.0, hit @ F[:, 1] / pitch[1] + (nv - 1) / 2.0], axis=1)


def _pose_from_matrix(P, pitch, shape):
    """Source, detector centre and orthonormal frame (unit u, unit v, normal) of a DLT matrix,
    with the detector put where its pitch is the known one."""
    virtual = Geometry.from_matrices(P[None], shape)  # detector at the isocentre's depth
    s = virtual.source[0]
    u, v = virtual.u[0], virtual.v[0]
    # nearest orthonormal pair to (u/|u|, v/|v|) (polar decomposition), then the normal
    M = np.stack([u / np.linalg.norm(u), v / np.linalg.norm(v)], axis=1)
    U, _, Vt = np.linalg.svd(M, full_matrices=False)
    Q = U @ Vt
    frame = np.stack([Q[:, 0], Q[:, 1], np.cross(Q[:, 0], Q[:, 1])], axis=1)
    if np.dot(frame[:, 2], virtual.detector[0] - s) < 0:  # keep the normal towards the detector
        frame[:, 2] *= -1
    # the virtual pixels are pitch x (virtual depth / true depth): scale out to the true pitch
    scale = 0.5 * (pitch[0] / np.linalg.norm(u) + pitch[1] / np.linalg.norm(v))
    d = s + scale * (virtual.detector[0] - s)
    return s, d, frame


def calibrate_from_markers(projections, nominal: Geometry, markers, *, detections: MarkerDetections | None = None,
                           bias_rounds: int = 2, fit_rounds: int = 1, **detect_options) -> MarkerCalibration:
    """The actual geometry of a marker-phantom scan, view by view.

    Parameters
    ----------
    projections : (n_views, nv, nu) line integrals of the scan (noisy is fine).
    nominal : the geometry the scan was meant to have (used to match balls to shadows, and for
        the detector's intrinsics: pixel pitch and shape, which the calibration keeps).
    markers : the :class:`phantoms.MarkerPhantom` scanned; its ball centres define the frame.
    detections : ball centres found earlier (skips :func:`detect_markers`).
    bias_rounds : rounds of sampling-bias correction (:func:`centroid_bias` with the current
        estimate, then a refit); 0 fits the raw centroids.
    fit_rounds : then rounds of :func:`fit_centres` (each ball's exact shadow fitted to its
        window with the current estimate, then a refit of the poses): less noisy than the
        centroids.  Needs ``projections``; 0 skips it.
    detect_options : passed to :func:`detect_markers`.

    Returns
    -------
    :class:`MarkerCalibration`: the calibrated :class:`cbct.Geometry` (per-view source,
    detector centre and axes) and the reprojection error per view (pixels).
    """
    nominal = _check_geometry(nominal)
    centres, _, _ = _ball_table(markers)
    if detections is None:
        detections = detect_markers(projections, nominal, markers, **detect_options)
    x, valid = detections.centres_px, detections.valid
    if x.shape[:2] != (nominal.n_views, centres.shape[0]):
        raise ValueError(f"detections: expected {nominal.n_views} views x {centres.shape[0]} balls, got {x.shape[:2]}")
    P_dlt = dlt_matrices(centres, x, valid)
    err_dlt = np.array([np.sqrt(np.mean(np.sum((_reproject(P_dlt[k:k + 1], centres[valid[k]])[0] - x[k, valid[k]]) ** 2,
                                               axis=1))) for k in range(nominal.n_views)])
    start = [_pose_from_matrix(P_dlt[k], nominal.pixel_pitch_mm[k], nominal.shape) for k in range(nominal.n_views)]
    geometry, err_fit = _fit_poses(centres, x, valid, nominal, start)
    if bias_rounds and detections.window_centre is None:
        raise ValueError("bias_rounds: the detections carry no windows (made by detect_markers); pass bias_rounds=0")
    for _ in range(int(bias_rounds)):
        # the sampling bias of each centroid, simulated with the current estimate, taken off
        corrected = x - centroid_bias(geometry, markers, detections)
        start = [(geometry.source[k], geometry.detector[k], _frame(geometry, k)) for k in range(nominal.n_views)]
        geometry, err_fit = _fit_poses(centres, corrected, valid, nominal, start)
    if fit_rounds and projections is None:
        raise ValueError("fit_rounds: the shadow fit needs the projections; pass them or fit_rounds=0")
    for _ in range(int(fit_rounds)):
        fitted = fit_centres(projections, geometry, markers, detections)
        start = [(geometry.source[k], geometry.detector[k], _frame(geometry, k)) for k in range(nominal.n_views)]
        geometry, err_fit = _fit_poses(centres, fitted, valid, nominal, start)
    return MarkerCalibration(geometry, err_fit, err_dlt, detections)


def _frame(geometry: Geometry, k: int) -> np.ndarray:
    uh = geometry.u[k] / np.linalg.norm(geometry.u[k])
    vh = geometry.v[k] / np.linalg.norm(geometry.v[k])
    return np.stack([uh, vh, np.cross(uh, vh)], axis=1)


def _fit_poses(centres, x, valid, nominal: Geometry, start):
    """Levenberg-Marquardt of each view's 9 pose parameters to its ball centres (pixels)."""
    from scipy.optimize import least_squares

    pitch = nominal.pixel_pitch_mm
    n = nominal.n_views
    source, detector, u, v = (np.empty((n, 3)) for _ in range(4))
    err_fit = np.empty(n)
    for k in range(n):  # views: a 9-parameter fit each, vectorised over the balls
        m = valid[k]
        Xk, xk = centres[m], x[k, m]
        s0, d0, frame0 = start[k]

        def residual(p, Xk=Xk, xk=xk, frame0=frame0, k=k):
            return (_view_pixels(p, frame0, Xk, pitch[k], nominal.shape) - xk).ravel()

        fit = least_squares(residual, np.concatenate([s0, d0, np.zeros(3)]), method="lm", x_scale="jac",
                            xtol=1e-12, ftol=1e-12)
        p = fit.x
        F = _rotvec_matrix(p[6:9]) @ frame0
        source[k], detector[k] = p[:3], p[3:6]
        u[k], v[k] = pitch[k, 0] * F[:, 0], pitch[k, 1] * F[:, 1]
        err_fit[k] = np.sqrt(np.mean(np.sum(fit.fun.reshape(-1, 2) ** 2, axis=1)))
    return Geometry(source, detector, u, v, nominal.shape), err_fit


def pose_errors(estimate: Geometry, truth: Geometry, *, align: str | None = None) -> dict:
    """Per-view differences between two geometries of the same views.

    Returns ``source_mm`` and ``detector_mm`` (n_views,) distances between the source positions
    and between the detector centres, and ``orientation_deg`` (n_views,) the angle of the
    rotation taking one detector frame (unit u, unit v, normal) to the other.

    ``align="rigid"`` first moves ``estimate`` by the one rigid motion of the whole scan that
    best fits its source and detector centres to ``truth``'s (least squares, Kabsch): the
    comparison for a geometry estimated from images of an unknown object, which cannot see a
    motion of scanner and object together.  The motion is returned too, as ``rotation`` (3x3)
    and ``translation_mm`` (3,), with ``x -> rotation @ x + translation_mm``.
    """
    estimate, truth = _check_geometry(estimate), _check_geometry(truth)
    if estimate.n_views != truth.n_views:
        raise ValueError(f"truth: expected {estimate.n_views} views, got {truth.n_views}")
    if align not in (None, "rigid"):
        raise ValueError(f"align: expected None or 'rigid', got {align!r}")
    motion = {}
    if align == "rigid":
        from robots.calibration import rigid_fit

        T = rigid_fit(np.vstack([estimate.source, estimate.detector]), np.vstack([truth.source, truth.detector]))
        motion = {"rotation": T[:3, :3], "translation_mm": T[:3, 3]}
        estimate = estimate.transformed(T[:3, :3], T[:3, 3])

    def frames(g):
        uh = g.u / np.linalg.norm(g.u, axis=1)[:, None]
        vh = g.v / np.linalg.norm(g.v, axis=1)[:, None]
        return np.stack([uh, vh, np.cross(uh, vh)], axis=2)

    R = np.einsum("nji,njk->nik", frames(estimate), frames(truth))
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return {
        "source_mm": np.linalg.norm(estimate.source - truth.source, axis=1),
        "detector_mm": np.linalg.norm(estimate.detector - truth.detector, axis=1),
        "orientation_deg": np.degrees(np.arccos(cos)),
        **motion,
    }
