"""Projectors and FDK against independent truths.

* forward projection: analytic ray-box and ray-ball chord lengths;
* matched backprojector: the adjoint identity <Ax, y> = <x, A^T y>;
* FDK: exact analytic line integrals of ellipsoids (closed-form ray-ellipsoid chords computed
  here with numpy, not with our projector) against the analytically voxelised object.
"""

from __future__ import annotations

import numpy as np
import pytest

import cbct
from cbct import projectors
from cbct.device import cuda_available
from cbct.fdk import (
    fdk,
    fdk_backproject,
    filter_projections,
    parker_weights,
    ramp_filter_response,
    trajectory_angles,
    view_weights,
)
from cbct.geometry import Geometry, VolumeGrid, circular_geometry, rotation_matrix
from cbct.projectors import backproject, forward_project

from _helpers import random_tilted_geometry

DEVICES = ["cpu"] + (["cuda"] if cuda_available() else [])


# -- analytic truth ----------------------------------------------------------------------------
class Ellipsoid:
    """Uniform ellipsoid: centre (mm), semi-axes (mm), rotation (columns = its axes), value."""

    def __init__(self, centre, semi_axes, value, rotation=None):
        self.centre = np.asarray(centre, dtype=np.float64)
        self.semi = np.asarray(semi_axes, dtype=np.float64)
        self.rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        self.value = float(value)

    def moved(self, R, t):
        return Ellipsoid(R @ self.centre + t, self.semi, self.value, R @ self.rotation)

    def chord(self, source, direction):
        """Chord length (mm) of the lines ``source + t direction`` (unit directions, (..., 3))."""
        M = self.rotation / self.semi[None, :]  # world -> unit-sphere frame is M^T (x - c)
        s = (source - self.centre) @ M
        d = direction @ M
        A = np.einsum("...k,...k->...", d, d)
        B = 2 * np.einsum("...k,...k->...", s, d)
        C = np.einsum("...k,...k->...", s, s) - 1.0
        disc = B * B - 4 * A * C
        return np.sqrt(np.maximum(disc, 0.0)) / A

    def inside(self, points):
        q = (points - self.centre) @ (self.rotation / self.semi[None, :])
        return np.einsum("...k,...k->...", q, q) <= 1.0


def line_integrals(geometry: Geometry, ellipsoids) -> np.ndarray:
    out = np.zeros((geometry.n_views, *geometry.shape))
    for k in range(geometry.n_views):
        direction = geometry.pixel_centres(k) - geometry.source[k]
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        for e in ellipsoids:
            out[k] += e.value * e.chord(geometry.source[k], direction)
    return out.astype(np.float32)


def voxelise(grid: VolumeGrid, ellipsoids, supersample: int = 3) -> np.ndarray:
    """Mean value over each voxel from ``supersample^3`` points per voxel."""
    x, y, z = grid.axes_mm()
    dx, dy, dz = grid.voxel_size_mm
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    out = np.zeros(grid.shape)
    for oz in offs:
        for oy in offs:
            for ox in offs:
                pts = np.stack(np.meshgrid(z + oz * dz, y + oy * dy, x + ox * dx, indexing="ij")[::-1], axis=-1)
                for e in ellipsoids:
                    out += e.value * e.inside(pts)
    return (out / supersample**3).astype(np.float32)


def shepp_logan(scale_mm: float):
    """The 3D modified Shepp-Logan (Toft's intensities), semi-axes and centres x scale_mm.

    One change: the brain ellipsoid is 7% smaller, so that the skull is about three voxels
    thick at 64^3 instead of one (a one-voxel shell of contrast 0.8 is pure partial-volume
    aliasing at this size and would dominate any correlation)."""
    table = [  # a, b, c, x0, y0, z0, phi (deg, about z), value
        (0.69, 0.92, 0.81, 0, 0, 0, 0, 1.0),
        (0.6624 * 0.93, 0.874 * 0.93, 0.78 * 0.93, 0, -0.0184, 0, 0, -0.8),
        (0.11, 0.31, 0.22, 0.22, 0, 0, -18, -0.2),
        (0.16, 0.41, 0.28, -0.22, 0, 0, 18, -0.2),
        (0.21, 0.25, 0.41, 0, 0.35, -0.15, 0, 0.1),
        (0.046, 0.046, 0.05, 0, 0.1, 0.25, 0, 0.1),
        (0.046, 0.046, 0.05, 0, -0.1, 0.25, 0, 0.1),
        (0.046, 0.023, 0.05, -0.08, -0.605, 0, 0, 0.1),
        (0.023, 0.023, 0.02, 0, -0.606, 0, 0, 0.1),
        (0.023, 0.046, 0.02, 0.06, -0.605, 0, 0, 0.1),
    ]
    return [
        Ellipsoid(np.array([x, y, z]) * scale_mm, np.array([a, b, c]) * scale_mm, val, rotation_matrix([0, 0, 1], np.deg2rad(phi)))
        for a, b, c, x, y, z, phi, val in table
    ]


def box_chords(geometry: Geometry, lo, hi) -> np.ndarray:
    """Length (mm) of each source-to-pixel half-line inside the box [lo, hi] (slab method)."""
    out = np.zeros((geometry.n_views, *geometry.shape))
    for k in range(geometry.n_views):
        d = geometry.pixel_centres(k) - geometry.source[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            a0 = (lo - geometry.source[k]) / d
            a1 = (hi - geometry.source[k]) / d
        a_min = np.maximum(np.nanmax(np.minimum(a0, a1), axis=-1), 0.0)
        a_max = np.nanmin(np.maximum(a0, a1), axis=-1)
        out[k] = np.maximum(a_max - a_min, 0.0) * np.linalg.norm(d, axis=-1)
    return out


def random_geometry(rng, n=6, shape=(10, 12), distance=60.0):
    """Arbitrary poses: source ``distance`` mm out in random directions, tilted detectors."""
    return random_tilted_geometry(rng, n, shape, source_mm=distance, detector_mm=0.8 * distance, jitter_mm=3,
                                  pitch_mm=(3.0, 3.5))


def grid_points(grid: VolumeGrid) -> np.ndarray:
    x, y, z = grid.axes_mm()
    return np.stack(np.meshgrid(z, y, x, indexing="ij")[::-1], axis=-1)


def correlation(a, b) -> float:
    return float(np.corrcoef(np.ravel(a), np.ravel(b))[0, 1])


# -- a 64^3 cone-beam scan shared by the FDK tests ---------------------------------------------
SID, SDD = 200.0, 400.0
GRID = VolumeGrid(64, 1.0)
DETECTOR = dict(source_to_isocentre_mm=SID, source_to_detector_mm=SDD, pixel_pitch_mm=1.6, shape=(80, 112))
BALL = [Ellipsoid([3.0, -2.0, 1.0], [20.0] * 3, 0.02)]


def circle(angles):
    return circular_geometry(angles, **DETECTOR)


def ball_interior_error(volume, ball, radius_fraction=0.7):
    """Relative deviation of the mean and the worst voxel inside ``radius_fraction`` of a ball."""
    e = ball[0]
    r = np.linalg.norm(grid_points(GRID) - e.centre, axis=-1)
    inner = volume[r < radius_fraction * e.semi[0]] / e.value
    return abs(inner.mean() - 1.0), np.abs(inner - 1.0).max()


# -- forward projection ------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
def test_siddon_is_exact_for_voxel_boxes(device):
    """Constant sub-boxes of voxels: Siddon gives the analytic ray-box chord (arbitrary poses,
    anisotropic voxels, off-centre grid); the whole grid gives the chord through the grid."""
    rng = np.random.default_rng(4)
    g = random_geometry(rng, n=5)
    grid = VolumeGrid((11, 9, 13), (1.1, 0.9, 0.7), origin_mm=(-3.9, -4.2, -3.3))
    lo_all, hi_all = grid.bounds_mm
    size = np.asarray(grid.voxel_size_mm)
    vol = np.ones(grid.shape, np.float32)
    sub = np.zeros(grid.shape, np.float32)
    sub[2:8, 1:6, 4:12] = 1.0  # z, y, x ranges
    lo_sub = lo_all + size * np.array([4, 1, 2])
    hi_sub = lo_all + size * np.array([12, 6, 8])
    for volume, (lo, hi) in ((vol, (lo_all, hi_all)), (sub, (lo_sub, hi_sub))):
        truth = box_chords(g, lo, hi)
        assert truth.max() > 3.0 and (truth > 0).mean() > 0.1  # the test rays do hit the box
        got = forward_project(volume, g, grid, device=device)
        np.testing.assert_allclose(got, truth, atol=2e-4 * truth.max(), rtol=0)


def voxelise_ball(grid: VolumeGrid, centre, radius, value, supersample: int = 4) -> np.ndarray:
    """Partial-volume ball: exact 0/1 away from the surface, ``supersample^3`` points per
    voxel in the shell of voxels the surface can cut."""
    pts = grid_points(grid)
    r = np.linalg.norm(pts - centre, axis=-1)
    out = (r < radius).astype(np.float64)
    shell = np.abs(r - radius) <= 0.5 * np.linalg.norm(grid.voxel_size_mm)
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    sub = np.stack(np.meshgrid(offs, offs, offs, indexing="ij"), axis=-1).reshape(-1, 3) * grid.voxel_size_mm
    out[shell] = (np.linalg.norm(pts[shell][:, None, :] + sub[None] - centre, axis=-1) < radius).mean(axis=1)
    return (value * out).astype(np.float32)


@pytest.fixture(scope="module")
def big_ball():
    grid = VolumeGrid(128, 1.0)
    ball = [Ellipsoid([1.5, -1.0, 2.0], [58.0] * 3, 0.5)]
    return grid, ball, voxelise_ball(grid, ball[0].centre, 58.0, 0.5)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("geometry_kind", ["circular", "arbitrary"])
def test_forward_projection_of_ball_matches_analytic_chords(device, geometry_kind, big_ball):
    """A partial-volume ball of radius 58 voxels.  Each ray's error is dominated by how the
    voxel grid cuts the surface where the ray crosses it (a fraction of a voxel per crossing,
    independent of the projector); Siddon's lengths themselves are exact (box test above), so
    for Siddon the mean is held to 0.5% and single rays to 1%; the trilinear interpolant is
    smoother, and every ray is held to 1%."""
    grid, ball, vol = big_ball
    if geometry_kind == "circular":
        g = circular_geometry(np.deg2rad([0.0, 37.0, 90.0, 211.0]), 400.0, 800.0, 6.0, (40, 48))
    else:
        g = random_geometry(np.random.default_rng(7), n=4, shape=(40, 48), distance=400.0)
        g = g.with_poses(u=g.u / 3.0 * 6.0, v=g.v / 3.5 * 6.0)
    truth = line_integrals(g, ball)
    interior = truth > 0.8 * 2 * 58.0 * 0.5  # rays through the inner 60% of the ball's radius
    assert interior.sum() > 1000
    exact = forward_project(vol, g, grid, method="siddon", device=device)
    march = forward_project(vol, g, grid, method="raymarch", n_steps=256, device=device)
    err_exact = np.abs(exact[interior] / truth[interior] - 1)
    err_march = np.abs(march[interior] / truth[interior] - 1)
    assert err_exact.mean() < 0.005 and err_exact.max() < 0.01
    assert err_march.max() < 0.01
    # rays that pass the ball (and its partial-volume shell) see nothing
    miss = line_integrals(g, [Ellipsoid(ball[0].centre, [61.0] * 3, 1.0)]) == 0
    assert miss.sum() > 100 and np.all(exact[miss] == 0) and np.all(march[miss] == 0)


# -- matched backprojector ---------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
def test_backproject_is_the_adjoint_of_siddon(device, monkeypatch):
    rng = np.random.default_rng(11)
    grid = VolumeGrid((10, 12, 9), (1.0, 0.8, 1.3), origin_mm=(-5.0, -4.0, -6.0))
    arbitrary = random_geometry(rng, n=5, shape=(9, 11), distance=40.0)
    # axis-aligned rays (exactly zero z direction in the central row) as an edge case
    ring = circular_geometry([0.0, np.pi / 2, 1.0], 40.0, 70.0, 1.5, (9, 11))
    for g in (arbitrary, ring):
        x = rng.normal(size=grid.shape).astype(np.float32)
        y = rng.normal(size=(g.n_views, *g.shape)).astype(np.float32)
        Ax = forward_project(x, g, grid, device=device).astype(np.float64)
        ATy = backproject(y, g, grid, device=device).astype(np.float64)
        lhs, rhs = np.vdot(Ax, y), np.vdot(x, ATy)
        assert abs(lhs - rhs) / (np.linalg.norm(Ax) * np.linalg.norm(y)) <= 1e-5
        assert np.linalg.norm(Ax) > 1 and np.linalg.norm(ATy) > 1
        if device == "cpu":
            # the CPU adjoint traces rays in z-slabs: any number of slabs gives the same volume
            for workers in (1, 3, 10):
                monkeypatch.setattr(projectors, "cpu_workers", lambda w=workers: w)
                np.testing.assert_allclose(backproject(y, g, grid, device="cpu"), ATy, rtol=0, atol=1e-5 * np.abs(ATy).max())
            monkeypatch.undo()


@pytest.mark.parametrize("device", DEVICES)
def test_joseph_backprojection_is_the_transpose_of_the_joseph_projector(device, monkeypatch):
    """The Joseph system matrix column by column (forward projections of unit volumes, on
    tilted poses that use all three plane axes): backproject(y, method="joseph") is A^T y
    voxel by voxel, on any number of CPU threads, and CGLS and SIRT with projector="joseph"
    follow the textbook iterations on that matrix."""
    from cbct.iterative import cgls

    rng = np.random.default_rng(12)
    grid = VolumeGrid((5, 6, 4), (1.0, 0.9, 1.2), origin_mm=(-1.5, -2.0, -2.5))
    g = random_geometry(rng, n=6, shape=(7, 8), distance=30.0)
    assert projectors._plane_axes(g, grid) == [0, 1, 2]
    units = np.eye(grid.n_voxels, dtype=np.float32).reshape(grid.n_voxels, *grid.shape)
    A = np.stack([forward_project(e, g, grid, method="joseph", n_steps=14, device=device).ravel() for e in units], axis=1)
    A = A.astype(np.float64)
    assert (A.sum(axis=0) > 0).all()  # every voxel is seen
    y = rng.normal(size=(g.n_views, *g.shape)).astype(np.float32)
    expected = (A.T @ y.ravel()).reshape(grid.shape)
    got = backproject(y, g, grid, method="joseph", n_steps=14, device=device)
    np.testing.assert_allclose(got, expected, rtol=0, atol=2e-6 * np.abs(expected).max())
    if device == "cpu":
        # z-slabs per thread: every element gets its adds in ray order, so the same bits on
        # any number of threads (down to one z-slice each)
        for workers in (1, 2, 3, grid.nz):
            monkeypatch.setattr(projectors, "cpu_workers", lambda w=workers: w)
            np.testing.assert_array_equal(backproject(y, g, grid, method="joseph", n_steps=14, device="cpu"), got)
        monkeypatch.undo()
    b = A @ rng.uniform(0.0, 0.05, grid.n_voxels) + 0.01 * rng.normal(size=A.shape[0])
    x, norms = cgls(b.reshape(y.shape).astype(np.float32), g, grid, iterations=4, projector="joseph", n_steps=14,
                    device=device)
    ref = _reference_cgls(A, b, 4)
    np.testing.assert_allclose(x.ravel(), ref, rtol=0, atol=2e-4 * np.abs(ref).max())
    from cbct.iterative import sirt

    x, _ = sirt(b.reshape(y.shape).astype(np.float32), g, grid, iterations=6, relaxation=1.5, lower=0.0,
                projector="joseph", n_steps=14, device=device)
    ref = _reference_sirt(A, b, 6, 1.5, 0.0)
    np.testing.assert_allclose(x.ravel(), ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    # the operator form: the solvers take a cbct.Projector (the same textbook references)
    from cbct.iterative import fista_tv

    op = cbct.Projector(g, grid, method="joseph", n_steps=14, device=device)
    b32 = b.reshape(y.shape).astype(np.float32)
    x_op, _ = sirt(op, b32, iterations=6, relaxation=1.5, lower=0.0)
    np.testing.assert_allclose(x_op.ravel(), ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    x_op, _ = cgls(op, b32, iterations=4)
    ref = _reference_cgls(A, b, 4)
    np.testing.assert_allclose(x_op.ravel(), ref, rtol=0, atol=2e-4 * np.abs(ref).max())
    os_op, os_norms = sirt(op, b32, iterations=2, subsets=3)
    os_conv, os_conv_norms = sirt(b32, g, grid, iterations=2, subsets=3, projector="joseph", n_steps=14, device=device)
    np.testing.assert_allclose(os_op, os_conv, rtol=0, atol=1e-6 * np.abs(os_conv).max())
    np.testing.assert_allclose(os_norms, os_conv_norms, rtol=1e-6)
    tv_op, _ = fista_tv(op, b32, tv_weight=0.01, iterations=3)
    tv_conv, _ = fista_tv(b32, g, grid, tv_weight=0.01, iterations=3, projector="joseph", n_steps=14, device=device)
    np.testing.assert_allclose(tv_op, tv_conv, rtol=0, atol=1e-6 * max(np.abs(tv_conv).max(), 1e-30))
    for call, message in ((lambda: sirt(op, b32, projector="joseph"), "^projector: not with a cbct.Projector"),
                          (lambda: cgls(op, b32, device=device), "^device: not with a cbct.Projector"),
                          (lambda: fista_tv(op, b32, grid, tv_weight=1.0), "^grid: not with a cbct.Projector"),
                          (lambda: cgls(b32, g), "^grid: expected a cbct.VolumeGrid with \\(projections, geometry, grid\\)")):
        with pytest.raises(ValueError, match=message):
            call()
    for call, message in ((lambda: backproject(y, g, grid, method="raymarch"), "method: expected 'siddon' or 'joseph'"),
                          (lambda: backproject(y, g, grid, n_steps=5), "n_steps: only meaningful"),
                          (lambda: cgls(y, g, grid, projector="distance"), "projector: expected one of 'siddon', 'joseph'"),
                          (lambda: cgls(y, g, grid, n_steps=5), "n_steps: only meaningful with projector='joseph'")):
        with pytest.raises(ValueError, match=message):
            call()


# -- FDK -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
def test_fdk_ball_interior_is_quantitative(device):
    g = circle(np.linspace(0, 2 * np.pi, 180, endpoint=False))
    vol = fdk(line_integrals(g, BALL), g, GRID, device=device)
    mean_err, worst = ball_interior_error(vol, BALL)
    assert mean_err < 0.01 and worst < 0.02
    truth = voxelise(GRID, BALL, supersample=2)
    assert correlation(vol[32], truth[32]) > 0.99


def _shepp_logan_case(geometry, R=np.eye(3), t=np.zeros(3), device="cpu"):
    phantom = [e.moved(R, t) for e in shepp_logan(28.0)]
    vol = fdk(line_integrals(geometry, phantom), geometry, GRID, device=device)
    truth = voxelise(GRID, phantom, supersample=3)
    return vol, truth, phantom


@pytest.mark.parametrize("device", DEVICES)
def test_fdk_shepp_logan_central_slice(device):
    g = circle(np.linspace(0, 2 * np.pi, 240, endpoint=False))
    vol, truth, phantom = _shepp_logan_case(g, device=device)
    z_mid = GRID.nz // 2
    pts = grid_points(GRID)[z_mid]
    fov = np.linalg.norm(pts[..., :2], axis=-1) < 30.0
    assert correlation(vol[z_mid][fov], truth[z_mid][fov]) >= 0.99
    # a uniform region (value 1 - 0.8 + 0.1 = 0.3, the large ellipsoid above the ventricles)
    region = np.linalg.norm(pts - np.array([0.0, 9.8, pts[0, 0, 2]]), axis=-1) < 2.5
    assert region.sum() >= 16 and np.allclose(truth[z_mid][region], 0.3)
    assert abs(vol[z_mid][region].mean() / 0.3 - 1) < 0.01


def test_fdk_of_a_rigidly_moved_scan_reconstructs_the_moved_object():
    """Tilt the whole scanner by 30 degrees and shift it; the object moves with it."""
    R = rotation_matrix([1.0, 0.4, 0.0], np.deg2rad(30.0))
    t = np.array([4.0, -3.0, 2.5])
    g = circle(np.linspace(0, 2 * np.pi, 180, endpoint=False))
    moved = g.transformed(R, t)
    angles = trajectory_angles(moved)
    np.testing.assert_allclose(abs(angles.axis @ (R @ [0, 0, 1])), 1.0, atol=1e-9)
    np.testing.assert_allclose(angles.centre_mm, t, atol=1e-6)

    ball = [e.moved(R, t) for e in BALL]
    vol = fdk(line_integrals(moved, ball), moved, GRID, device="cpu")
    mean_err, worst = ball_interior_error(vol, ball)
    assert mean_err < 0.01 and worst < 0.02

    # Shepp-Logan: the moved scan is as good as the nominal one, on the moved central plane
    nominal, truth_n, _ = _shepp_logan_case(g)
    tilted, truth_t, _ = _shepp_logan_case(moved, R, t)
    pts = grid_points(GRID)
    local = (pts - t) @ R  # coordinates in the moved scanner's frame
    near_plane = (np.abs(local[..., 2]) < 2.0) & (np.linalg.norm(local[..., :2], axis=-1) < 28.0)
    near_plane_n = (np.abs(pts[..., 2]) < 2.0) & (np.linalg.norm(pts[..., :2], axis=-1) < 28.0)
    r_nominal = correlation(nominal[near_plane_n], truth_n[near_plane_n])
    r_moved = correlation(tilted[near_plane], truth_t[near_plane])
    assert r_nominal > 0.98 and r_moved > r_nominal - 0.01


def _turn_detectors(g: Geometry, axis_name: str, degrees: float) -> Geometry:
    """Turn every detector about its own centre: about ``v`` or ``u`` (tilt) or the normal (roll)."""
    u, v = g.u.copy(), g.v.copy()
    for k in range(g.n_views):  # a loop over views
        axis = {"u": u[k], "v": v[k], "normal": np.cross(u[k], v[k])}[axis_name]
        R = rotation_matrix(axis, np.deg2rad(degrees))
        u[k], v[k] = R @ u[k], R @ v[k]
    return g.with_poses(u=u, v=v)


@pytest.mark.parametrize("axis_name, degrees", [("v", 20.0), ("u", 15.0), ("normal", 5.0)])
def test_fdk_with_tilted_and_rolled_detectors(axis_name, degrees):
    g = _turn_detectors(circle(np.linspace(0, 2 * np.pi, 120, endpoint=False)), axis_name, degrees)
    mean_err, worst = ball_interior_error(fdk(line_integrals(g, BALL), g, GRID, device="cpu"), BALL)
    assert mean_err < 0.01 and worst < 0.02


def test_fdk_with_unevenly_spaced_views():
    rng = np.random.default_rng(5)
    gaps = rng.uniform(0.2, 1.8, size=150)
    angles = np.cumsum(gaps) / gaps.sum() * 2 * np.pi + 0.3
    g = circle(angles)
    p = line_integrals(g, BALL)
    mean_err, worst = ball_interior_error(fdk(p, g, GRID, device="cpu"), BALL)
    assert mean_err < 0.02 and worst < 0.03
    # weights follow the actual gaps and sum to pi (half the circle: full-scan redundancy)
    w = view_weights(g)
    assert abs(w.sum() - np.pi) < 1e-9
    # view k sits gaps[k] after view k-1 and gaps[k+1] before view k+1 (wrapping round)
    np.testing.assert_allclose(w, 0.25 * (gaps + np.roll(gaps, -1)) / gaps.sum() * 2 * np.pi, rtol=1e-6)


def test_fdk_short_scan_with_parker_weights():
    nu, pitch = DETECTOR["shape"][1], DETECTOR["pixel_pitch_mm"]
    fan_half = np.arctan((nu - 1) / 2 * pitch / SDD)
    span = np.pi + 2 * fan_half
    g = circle(np.linspace(0.4, 0.4 + span, 140))
    angles = trajectory_angles(g)
    assert angles.is_short_scan
    np.testing.assert_allclose(angles.fan_half_angle_rad, fan_half, rtol=1e-9)
    np.testing.assert_allclose(angles.coverage_rad, span, rtol=1e-9)
    p = line_integrals(g, BALL)
    mean_err, worst = ball_interior_error(fdk(p, g, GRID, device="cpu"), BALL)
    assert mean_err < 0.02 and worst < 0.03
    # Parker weights: conjugate rays sum to one; the scan ends fade to zero
    w = parker_weights(g)
    assert w.min() >= 0 and w.max() <= 1
    # (the two edge columns have gamma = +-G exactly: a zero-width transition, measure zero)
    assert w[0][:, 1:-1].max() < 0.05 and w[-1][:, 1:-1].max() < 0.05
    # without Parker weights (full-scan weighting forced) the same data is visibly wrong
    _, worst_full = ball_interior_error(fdk(p, g, GRID, short_scan=False, device="cpu"), BALL)
    assert worst_full > 0.03


def test_parker_weights_sum_to_one_over_conjugate_rays():
    """Mid-plane rays: (beta, gamma) is measured again at beta +- pi + 2 gamma with -gamma; the
    weights of all measurements of a ray inside the scan must add up to one."""
    from cbct.fdk import _parker

    G = np.deg2rad(12.0)
    span = np.pi + 2 * G
    beta = np.linspace(0, span, 401)[:, None]
    gamma = 0.999 * np.linspace(-G, G, 41)[None, :]  # the sinogram's corners are measure-zero ties
    total = _parker(beta, gamma, G)
    for other in (beta + np.pi + 2 * gamma, beta - np.pi + 2 * gamma):
        inside = (other >= 0) & (other <= span)
        total = total + np.where(inside, _parker(np.clip(other, 0, span), -gamma, G), 0.0)
    np.testing.assert_allclose(total, 1.0, atol=1e-12)


def test_trajectory_fit_falls_back_to_the_isocentre_for_scattered_poses():
    g = random_geometry(np.random.default_rng(3), n=12, shape=(20, 24), distance=200.0)
    angles = trajectory_angles(g)
    np.testing.assert_allclose(np.cross(angles.centre_mm, angles.axis), 0.0, atol=1e-9)  # on the axis through 0
    assert abs(angles.step_rad.sum() - 2 * np.pi) < 1e-9
    vol = fdk(np.ones((12, 20, 24), np.float32), g, VolumeGrid(8, 4.0), short_scan=False, device="cpu")
    assert np.all(np.isfinite(vol))


@pytest.mark.parametrize("window", ["ram-lak", "shepp-logan", "cosine", "hamming", "hann"])
def test_ramp_filter_windows(window):
    n = 256
    H = ramp_filter_response(n, window)
    nu = np.arange(n // 2 + 1) / (n // 2)
    ramp = nu / 2  # |f| in cycles per sample for unit pitch
    windows = {
        "ram-lak": np.ones_like(nu),
        "shepp-logan": np.sin(np.pi * nu / 2) / np.where(nu > 0, np.pi * nu / 2, 1) + (nu == 0),
        "cosine": np.cos(np.pi * nu / 2),
        "hamming": 0.54 + 0.46 * np.cos(np.pi * nu),
        "hann": 0.5 + 0.5 * np.cos(np.pi * nu),
    }
    band = nu > 0.05
    np.testing.assert_allclose(H[band], (ramp * windows[window])[band], atol=2e-3)
    assert abs(H[0]) < 2e-3  # the spatial ramp has (almost) no DC
    half = ramp_filter_response(n, window, cutoff=0.5)
    assert np.all(half[nu > 0.5] == 0)


@pytest.mark.parametrize("window", ["shepp-logan", "hann"])
def test_fdk_windows_keep_uniform_regions(window):
    g = circle(np.linspace(0, 2 * np.pi, 120, endpoint=False))
    vol = fdk(line_integrals(g, BALL), g, GRID, filter=window, cutoff=0.8, device="cpu")
    mean_err, _ = ball_interior_error(vol, BALL, radius_fraction=0.6)
    assert mean_err < 0.01


def test_fdk_steps_compose_and_report_progress():
    g = circle(np.linspace(0, 2 * np.pi, 60, endpoint=False))
    grid = VolumeGrid(24, 2.0)
    p = line_integrals(g, BALL)
    calls = []
    whole = fdk(p, g, grid, device="cpu", progress=lambda done, total: calls.append((done, total)))
    assert calls and calls[-1] == (60, 60) and all(b >= a for (a, _), (b, _) in zip(calls, calls[1:]))
    steps = fdk_backproject(filter_projections(p, g), g, grid, view_weights=view_weights(g), device="cpu")
    np.testing.assert_allclose(steps, whole, atol=1e-5 * np.abs(whole).max())


# -- optimised backprojection kernels ---------------------------------------------------------------
def _bilinear_backprojection_numpy(filtered, geometry, grid, weights):
    """Independent reference: project every voxel centre with Geometry.to_matrices and sample with
    scipy's bilinear interpolation (zero outside), weight / w^2, summed over views (float64)."""
    from scipy.ndimage import map_coordinates

    pts = grid_points(grid).reshape(-1, 3)
    hom = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
    out = np.zeros(len(pts))
    for k, P in enumerate(geometry.to_matrices()):
        h = hom @ P.T
        i, j, w = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2], h[:, 2]
        val = map_coordinates(filtered[k].astype(np.float64), [j, i], order=1, mode="grid-constant", cval=0.0)
        out += weights[k] / w**2 * val
    return out.reshape(grid.shape)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kernel", ["columns", "half", "texture", "voxel"])
def test_backprojection_kernels_match_an_independent_bilinear_reference(device, kernel):
    rng = np.random.default_rng(7)
    g = random_geometry(rng, n=5, shape=(17, 23), distance=70.0)
    # an odd number of slices, not a multiple of the kernels' column length, off-centre grid
    grid = VolumeGrid((13, 11, 12), (1.1, 0.9, 1.3), origin_mm=(-6.0, -4.0, -7.5))
    filtered = rng.standard_normal((g.n_views, *g.shape)).astype(np.float32)
    weights = rng.uniform(0.5, 1.5, g.n_views)
    ref = _bilinear_backprojection_numpy(filtered, g, grid, weights)
    got = fdk_backproject(filtered, g, grid, view_weights=weights, device=device, backprojector=kernel)
    # the CUDA texture unit interpolates with 8-bit weights: error ~ 1/256 of pixel differences;
    # "half" samples float16 copies of the views: within float16's rounding, above float32's
    # (so it really is the half-precision path)
    tol = 1e-2 if (kernel == "texture" and device != "cpu") else 1e-3 if kernel == "half" else 2e-5
    error = np.abs(got - ref).max() / np.abs(ref).max()
    assert error <= tol
    if kernel == "half":
        assert error > 2e-5


def _cpu_backprojection(filtered, g, grid, weights, cpu_tuned=True, device="cpu"):
    from cbct.fdk import _Backprojector, _voxel_matrices

    bp = _Backprojector(grid, device, "columns", cpu_tuned=cpu_tuned)
    bp.add(filtered, _voxel_matrices(g, grid), weights)
    return bp, bp.result(False)


def _circle_and_tilted_case(seed, n_tilted, grid):
    """Four circular views and ``n_tilted`` tilted random poses (21 x 25 pixels) in one geometry,
    random filtered views and view weights, and their float64 reference backprojection on ``grid``."""
    rng = np.random.default_rng(seed)
    g = cbct.concatenate([circular_geometry(rng.uniform(0, 2 * np.pi, 4), 90.0, 150.0, (2.0, 1.6), (21, 25)),
                          random_geometry(rng, n=n_tilted, shape=(21, 25), distance=90.0)])
    filtered = rng.standard_normal((g.n_views, *g.shape)).astype(np.float32)
    weights = rng.uniform(0.5, 1.5, g.n_views)
    return g, filtered, weights, _bilinear_backprojection_numpy(filtered, g, grid, weights)


@pytest.mark.skipif(not cuda_available(), reason="no CUDA GPU")
def test_long_column_kernel_on_cuda_matches_the_bilinear_reference():
    grid = VolumeGrid((45, 14, 13), (0.9, 1.1, 0.8), origin_mm=(-3.0, 2.0, -4.0))
    g, filtered, weights, ref = _circle_and_tilted_case(23, 3, grid)
    bp, got = _cpu_backprojection(filtered, g, grid, weights, True, device="cuda")
    assert bp.cpu_columns
    assert np.abs(got - ref).max() <= 2e-5 * np.abs(ref).max()


def test_cpu_column_kernels_match_the_bilinear_reference_on_both_paths(monkeypatch):
    """The CPU column kernel's two paths (constant depth along the column: circular views,
    also with rounding noise in their matrices; a divide per sample: tilted random poses),
    mixed in one call, and the GPU-oriented column kernel run on the CPU, against the float64
    reference.  Columns of 32 voxels: 45 slices make a full and a partial column; 3 threads
    make 12 blocks, so z- and y-offsets are exercised."""
    from cbct.fdk import _zero_negligible_z_steps, _voxel_matrices

    monkeypatch.setenv("CBCT_CPU_THREADS", "3")
    rng = np.random.default_rng(17)
    circ = circular_geometry(rng.uniform(0, 2 * np.pi, 4), 90.0, 150.0, (2.0, 1.6), (21, 25))
    # a circle whose axis is off z by rounding noise: the matrices' z-steps of w and i w ~1e-14
    turned = circular_geometry(rng.uniform(0, 2 * np.pi, 3), 90.0, 150.0, (2.0, 1.6), (21, 25)).transformed(
        rotation_matrix([1.0, 0.0, 0.0], 1e-13))
    tilted = random_geometry(rng, n=4, shape=(21, 25), distance=90.0)
    g = cbct.concatenate([circ, turned, tilted])
    grid = VolumeGrid((45, 14, 13), (0.9, 1.1, 0.8), origin_mm=(-3.0, 2.0, -4.0))
    m = _voxel_matrices(g, grid)
    assert np.all(m[4:7][:, [2, 10]] != 0)  # the noise is there before ...
    snapped = _zero_negligible_z_steps(m, grid.shape)
    assert np.all(snapped[:7][:, [2, 10]] == 0)  # ... and gone after; the tilted views keep theirs
    assert np.all(snapped[7:][:, [2, 10]] == m[7:][:, [2, 10]]) and np.all(np.abs(m[7:, 10]) > 1e-6)
    filtered = rng.standard_normal((g.n_views, *g.shape)).astype(np.float32)
    weights = rng.uniform(0.5, 1.5, g.n_views)
    ref = _bilinear_backprojection_numpy(filtered, g, grid, weights)
    for cpu_tuned in (True, False):
        bp, got = _cpu_backprojection(filtered, g, grid, weights, cpu_tuned)
        assert bp.cpu_columns == cpu_tuned
        assert np.abs(got - ref).max() <= 2e-5 * np.abs(ref).max()
    # each path alone (the circle only, the tilted poses only)
    for part in (slice(0, 7), slice(7, None)):
        sub = g[np.arange(g.n_views)[part]]
        ref = _bilinear_backprojection_numpy(filtered[part], sub, grid, weights[part])
        _, got = _cpu_backprojection(filtered[part], sub, grid, weights[part])
        assert np.abs(got - ref).max() <= 2e-5 * np.abs(ref).max()


@pytest.mark.parametrize("device", DEVICES)
def test_quad_stack_kernels_match_the_bilinear_reference_on_both_paths(device, monkeypatch):
    """The quad-stack column kernels (8 and 16 voxels per thread, float32 and float16 quads,
    rows tested or clamped into the border, f16x2 row interpolation)
    on circular views (constant column and depth along z) and tilted random poses in one
    call, in two view chunks, with a grid whose planes are not a multiple of the column length
    and whose x, y are not multiples of the 32 x 8 thread tiles, against the float64 reference."""
    from cbct.fdk import _QUAD_KERNELS, _Backprojector, _voxel_matrices

    grid = VolumeGrid((37, 11, 35), (0.9, 1.1, 0.8), origin_mm=(-3.0, 2.0, -14.0))
    # (the grid's planes project above the detector's first row and past its last one)
    g, filtered, weights, ref = _circle_and_tilted_case(29, 4, grid)
    m = _voxel_matrices(g, grid)
    kernels = dict(_QUAD_KERNELS)  # the library's settings, and the benchmarks' where the tree has them
    try:
        from benchmarks import quad_variants
    except ImportError:  # the installed package without the source tree's benchmarks/
        pass
    else:
        quad_variants.register(kernels)
        assert len(kernels) == 5 and {c for c, *_ in kernels.values()} == {8, 16}
    for name, (column, half, clamped, packed) in kernels.items():
        monkeypatch.setitem(_QUAD_KERNELS, name, (column, half, clamped, packed))
        bp = _Backprojector(grid, device, name)
        bp.add(filtered[:3], m[:3], weights[:3])
        bp.add(filtered[3:], m[3:], weights[3:])
        got = bp.result(False)
        # float16 quads round each filtered value to 11 significant bits
        tol = 1e-3 if half else 2e-5
        assert np.abs(got - ref).max() <= tol * np.abs(ref).max(), name
        assert np.abs(got - ref).max() > 0  # the reference is independent: some rounding differs


def test_device_filter_fallback_releases_the_failed_attempts_buffers(monkeypatch):
    """When the device filter fails (e.g. a tile FFT that does not compile) and Warp keeps the
    exception, the buffers the failed attempt allocated must not stay alive through its
    traceback (on an H200 that held 10 GB through an out-of-core run); the host fallback gives
    the host filter's numbers."""
    import gc
    import warnings
    import weakref

    from cbct.fdk import _DeviceFilter, _filter_chunk, trajectory_angles

    g = circle(np.linspace(0, 2 * np.pi, 6, endpoint=False))
    p = np.random.default_rng(3).random((6, *g.shape)).astype(np.float32)
    angles = trajectory_angles(g)
    kept, refs = [], []

    def failing(self, projections, a, b, pre_weight=None):
        buffer = np.ones(1 << 16)  # stands for the uploaded views and packed rows
        refs.append(weakref.ref(buffer))
        error = RuntimeError("Failed to compile LTO 'fft_4096_64_90_forward_5'")
        kept.append(error)  # as Warp records a module's build error
        raise error

    import importlib

    fdk_module = importlib.import_module("cbct.fdk")  # the module (cbct.fdk is also the function)
    monkeypatch.setattr(_DeviceFilter, "_on_device", failing)
    monkeypatch.setattr(fdk_module, "_FAILED_DEVICE_FILTERS", set())
    f = _DeviceFilter(g, angles, "ram-lak", 1.0, "cpu")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = f(p, 0, 6).numpy()
    assert f.fallback and any("filtering on the host instead" in str(w.message) for w in caught)
    gc.collect()
    assert refs and refs[0]() is None
    np.testing.assert_allclose(out[:, 1:-1, 1:-1], _filter_chunk(p, g, 0, 6, angles, "ram-lak", 1.0), rtol=1e-6,
                               atol=1e-6)
    assert np.all(out[:, 0] == 0) and np.all(out[:, :, -1] == 0)
    # a second filter of the same row length in this process goes to the host at once, silently
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = _DeviceFilter(g, angles, "ram-lak", 1.0, "cpu")(p, 0, 6).numpy()
    assert len(refs) == 1 and not caught
    np.testing.assert_array_equal(again, out)


def test_cpu_blocks_tile_the_volume_in_whole_columns():
    from cbct.fdk import _cpu_blocks

    for nz, ny, column, workers in ((128, 128, 32, 2), (45, 14, 32, 3), (7, 3, 32, 8), (100, 1, 8, 4), (64, 9, 32, 1)):
        blocks = _cpu_blocks(nz, ny, column, workers)
        cover = np.zeros((nz, ny), dtype=int)
        for (z0, z1), (y0, y1) in blocks:
            assert z0 % column == 0 and (z1 % column == 0 or z1 == nz) and 0 <= z0 < z1 <= nz and 0 <= y0 < y1 <= ny
            cover[z0:z1, y0:y1] += 1
        assert np.all(cover == 1)
        assert len(blocks) == 1 if workers == 1 else len(blocks) >= min(workers, -(-nz // column) * ny)


def test_threaded_bordered_host_filter_equals_the_plain_host_filter(monkeypatch):
    from cbct.fdk import _filter_bordered, _filter_chunk

    import sys

    # many pieces of one or two views (the submodule, not the function cbct.fdk)
    monkeypatch.setattr(sys.modules["cbct.fdk"], "_HOST_FILTER_PIECE_PIXELS", 300)
    rng = np.random.default_rng(3)
    g = _turn_detectors(circle(np.linspace(0, 2 * np.pi, 9, endpoint=False)), "v", 10.0)
    proj = rng.random((g.n_views, *g.shape)).astype(np.float32)
    angles = trajectory_angles(g)
    pre = rng.uniform(0.5, 1.0, proj.shape).astype(np.float32)
    for window, weights in (("ram-lak", None), ("hann", pre)):
        plain = _filter_chunk(proj[2:8], g, 2, 8, angles, window, 0.7, None if weights is None else weights[2:8])
        stack = _filter_bordered(proj[2:8], g, 2, 8, angles, window, 0.7, None if weights is None else weights[2:8])
        assert stack.shape == (6, g.nv + 2, g.nu + 2)
        assert np.all(stack[:, [0, -1], :] == 0) and np.all(stack[:, :, [0, -1]] == 0)
        np.testing.assert_allclose(stack[:, 1:-1, 1:-1], plain, rtol=0, atol=1e-6 * np.abs(plain).max())


# -- devices ---------------------------------------------------------------------------------------
@pytest.mark.skipif(not cuda_available(), reason="no CUDA GPU")
def test_cuda_and_cpu_compute_the_same_function():
    rng = np.random.default_rng(2)
    g = random_geometry(rng, n=4, shape=(16, 20), distance=60.0)
    grid = VolumeGrid((14, 16, 18), (1.0, 1.1, 0.9))
    x = rng.random(grid.shape).astype(np.float32)
    y = rng.random((g.n_views, *g.shape)).astype(np.float32)
    for method in ("siddon", "raymarch"):
        a, b = (forward_project(x, g, grid, method=method, device=d) for d in ("cpu", "cuda"))
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * a.max())
    a, b = (backproject(y, g, grid, device=d) for d in ("cpu", "cuda"))
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * a.max())
    c = circle(np.linspace(0, 2 * np.pi, 40, endpoint=False))
    p = line_integrals(c, BALL)
    a, b = (fdk(p, c, VolumeGrid(24, 2.0), device=d) for d in ("cpu", "cuda"))
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * np.abs(a).max())


@pytest.mark.skipif(not cuda_available(), reason="no CUDA GPU")
def test_every_cuda_kernel_variant_matches_the_cpu():
    """Each GPU-only path (texture sampling of the ray-marcher, the column, texture and voxel
    backprojection kernels, the tile-FFT device filter) against the CPU on one tilted scan.
    Hardware texture filtering keeps 8 fractional bits, hence the looser texture tolerances."""
    rng = np.random.default_rng(5)
    g = random_geometry(rng, n=6, shape=(24, 30), distance=70.0)
    grid = VolumeGrid((20, 22, 18), (1.0, 0.9, 1.1))
    x = rng.random(grid.shape).astype(np.float32)
    ref = forward_project(x, g, grid, method="raymarch", device="cpu")
    for sampler, tol in (("exact", 1e-4), ("texture", 5e-3), ("texture-half", 5e-3)):
        got = forward_project(x, g, grid, method="raymarch", sampler=sampler, device="cuda")
        assert np.abs(got - ref).max() <= tol * np.abs(ref).max(), sampler
    c = circle(np.linspace(0, 2 * np.pi, 40, endpoint=False))
    p = line_integrals(c, BALL)
    grid = VolumeGrid(24, 2.0)
    import warnings

    warnings.simplefilter("error")  # the device filter's host fallback warns: that is a failure here
    for window in ("ram-lak", "hann"):
        cpu = fdk(p, c, grid, filter=window, device="cpu")
        for kernel, tol in (("columns", 1e-4), ("half", 1e-3), ("voxel", 1e-4), ("texture", 5e-3)):
            got = fdk(p, c, grid, filter=window, backprojector=kernel, device="cuda")
            assert np.abs(got - cpu).max() <= tol * np.abs(cpu).max(), (window, kernel)


@pytest.mark.parametrize("device", DEVICES)
def test_device_arrays_in_and_out(device):
    import warp as wp

    g = circle(np.linspace(0, 2 * np.pi, 8, endpoint=False))
    grid = VolumeGrid(16, 3.0)
    x = voxelise(grid, BALL, supersample=1)
    host = forward_project(x, g, grid, device=device)
    dev = forward_project(wp.array(x, device=device), g, grid, device=device, return_device=True)
    assert isinstance(dev, wp.array) and dev.shape == host.shape
    np.testing.assert_array_equal(dev.numpy(), host)
    back = backproject(dev, g, grid, device=device, return_device=True)
    np.testing.assert_allclose(back.numpy(), backproject(host, g, grid, device=device), rtol=1e-6, atol=1e-6)


# -- bad input ---------------------------------------------------------------------------------------
def test_bad_input_raises_clear_value_errors():
    g = circle(np.linspace(0, 2 * np.pi, 6, endpoint=False))
    grid = VolumeGrid(8, 2.0)
    vol = np.zeros(grid.shape, np.float32)
    proj = np.zeros((6, *g.shape), np.float32)
    cases = [
        (lambda: forward_project(np.zeros((8, 8, 7)), g, grid), r"volume: expected shape \(8, 8, 8\)"),
        (lambda: backproject(proj[:5], g, grid), r"projections: expected shape \(6, 80, 112\)"),
        (lambda: fdk(proj[:, :4], g, grid), r"projections: expected shape"),
        (lambda: forward_project(np.full(grid.shape, np.nan), g, grid), "volume: contains non-finite"),
        (lambda: fdk(np.where(proj == 0, np.inf, proj), g, grid), "projections: contains non-finite"),
        (lambda: forward_project(vol, g, grid, method="distance-driven"), "method: expected"),
        (lambda: forward_project(vol, g, grid, method="raymarch", n_steps=0), "n_steps: expected a positive"),
        (lambda: forward_project(vol, g, grid, n_steps=10), "n_steps: only meaningful"),
        (lambda: fdk(proj, g, grid, filter="butterworth"), "filter: expected one of"),
        (lambda: fdk(proj, g, grid, cutoff=1.5), r"cutoff: expected .* \(0, 1\]"),
        (lambda: fdk(proj, g, grid, device="tpu"), "device: expected"),
        (lambda: forward_project(vol, "not a geometry", grid), "geometry: expected a cbct.Geometry"),
        (lambda: fdk(proj, g, (8, 8, 8)), "grid: expected a cbct.VolumeGrid"),
        (lambda: fdk_backproject(proj, g, grid, view_weights=np.ones(5)), "view_weights: expected 6"),
        # a grid reaching behind the source (SID = 200 mm)
        (lambda: fdk(proj, g, VolumeGrid(8, 60.0)), "grid: some voxels lie behind"),
        (lambda: fdk_backproject(proj, g, VolumeGrid(8, 60.0)), "grid: some voxels lie behind"),
        # a short scan that does not cover 180 degrees + fan angle
        (lambda: fdk(proj[:4], circle(np.linspace(0, 2.0, 4)), grid, short_scan=True), "short_scan: views cover"),
        # geometry problems are caught when the geometry is built
        (lambda: Geometry.from_vectors([0, 0, 100.0], [0, 0, -100.0], [1.0, 0, 0], [2.0, 0, 0], (4, 4)), "parallel"),
        (lambda: Geometry.from_vectors([0, 0, 0.0], [0, 0, 0.0], [1.0, 0, 0], [0, 1.0, 0], (4, 4)), "detector plane"),
        (lambda: Geometry.from_vectors(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), (4, 4)), "empty"),
    ]
    for call, message in cases:
        with pytest.raises(ValueError, match=message):
            call()


def test_public_names_are_importable_from_cbct():
    for name in ("forward_project", "backproject", "fdk", "filter_projections", "fdk_backproject", "view_weights", "parker_weights", "trajectory_angles", "Projector"):
        assert callable(getattr(cbct, name))


def test_device_filter_pipeline_matches_the_host_filter():
    """kernels.filtering (the CUDA path: packed complex rows, tile FFT, per-pixel factors from
    per-view constants) against the scipy host path, run here on the CPU device."""
    from cbct.fdk import _DeviceFilter, _filter_chunk, trajectory_angles

    rng = np.random.default_rng(11)
    g = _turn_detectors(circle(np.linspace(0, 2 * np.pi, 5, endpoint=False)), "v", 10.0)
    g = Geometry.from_vectors(g.source, g.detector, g.u, g.v, (7, 19))  # odd rows: a half-filled last pair
    proj = rng.random((g.n_views, *g.shape)).astype(np.float32)
    pre = rng.uniform(0.5, 1.0, proj.shape).astype(np.float32)
    angles = trajectory_angles(g)
    for window, weights in (("ram-lak", None), ("hann", pre)):
        host = _filter_chunk(proj[1:4], g, 1, 4, angles, window, 0.8, None if weights is None else weights[1:4])
        dev = _DeviceFilter(g, angles, window, 0.8, "cpu")(proj[1:4], 1, 4, None if weights is None else weights[1:4])
        out = dev.numpy()
        assert np.all(out[:, 0, :] == 0) and np.all(out[:, -1, :] == 0) and np.all(out[:, :, [0, -1]] == 0)
        np.testing.assert_allclose(out[:, 1:-1, 1:-1], host, rtol=0, atol=2e-5 * np.abs(host).max())


@pytest.mark.parametrize("device", DEVICES)
def test_texture_raymarch_matches_the_exact_raymarch(device):
    rng = np.random.default_rng(5)
    g = random_geometry(rng, n=3, shape=(9, 11), distance=60.0)
    grid = VolumeGrid((10, 12, 9), (1.2, 0.8, 1.0), origin_mm=(-5.0, -3.0, -4.0))
    x = rng.random(grid.shape).astype(np.float32)
    exact = forward_project(x, g, grid, method="raymarch", n_steps=64, device=device)
    tex = forward_project(x, g, grid, method="raymarch", n_steps=64, device=device, sampler="texture")
    # software filtering on the CPU is exact; CUDA's 8-bit weights cost up to ~1/256 per sample
    tol = 1e-2 if device != "cpu" else 1e-5
    assert np.abs(tex - exact).max() <= tol * np.abs(exact).max()
    # float16 texels: each voxel rounded to 11 significant bits (2^-11 relative at most)
    half = forward_project(x, g, grid, method="raymarch", n_steps=64, device=device, sampler="texture-half")
    assert np.abs(half - exact).max() <= (1e-2 if device != "cpu" else 5e-4) * np.abs(exact).max()
    assert np.abs(half - tex).max() > 0  # the rounding is really there


def _joseph_numpy(volume, geometry, grid, n_steps):
    """Independent float64 Joseph sum: each ray's dominant axis (voxel units), its samples where
    the planes ``-0.5 + (m + 0.5) (n_A + 1) / n_steps`` (``n_steps="voxel-centres"``: ``m + 0.5``,
    ``m < n_A``, spacing one voxel) cross its chord through the support box ``[-0.5, n + 0.5]``
    (edge-index units), trilinear values from scipy (zero outside)."""
    from scipy.ndimage import map_coordinates

    size = np.asarray(grid.voxel_size_mm, dtype=np.float64)
    lower = np.asarray(grid.bounds_mm[0], dtype=np.float64)
    n_xyz = np.array(grid.shape[::-1], dtype=np.float64)
    padded = np.pad(volume.astype(np.float64), 1)
    out = np.zeros((geometry.n_views, *geometry.shape))
    for k in range(geometry.n_views):
        s = (geometry.source[k] - lower) / size
        d = ((geometry.pixel_centres(k) - lower) / size - s).reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            a0 = (-0.5 - s) / d
            a1 = (n_xyz + 0.5 - s) / d
        a_min = np.maximum(np.nanmax(np.minimum(a0, a1), axis=1), 0.0)
        a_max = np.nanmin(np.maximum(a0, a1), axis=1)
        axis = np.argmax(np.abs(d), axis=1)
        rows = np.arange(len(d))
        d_axis = d[rows, axis]
        if n_steps == "voxel-centres":  # the planes through the voxel centres m + 0.5, m < n_A
            h = np.ones(len(d))
            m = np.arange(int(n_xyz.max()))[None, :]
            planes = 0.5 + m * h[:, None]
            exists = m < n_xyz[axis][:, None]
        else:
            h = (n_xyz[axis] + 1) / n_steps
            planes = -0.5 + (np.arange(n_steps)[None, :] + 0.5) * h[:, None]  # (rays, n_steps)
            exists = True
        a = (planes - s[axis][:, None]) / d_axis[:, None]
        inside = (a >= a_min[:, None]) & (a <= a_max[:, None]) & exists
        points = s[None, None, :] + a[..., None] * d[:, None, :]  # (rays, n_steps, xyz)
        coords = points[..., ::-1] - 0.5 + 1.0  # (z, y, x) array indices in the padded volume
        values = map_coordinates(padded, coords.reshape(-1, 3).T, order=1, mode="nearest").reshape(a.shape)
        sums = np.where(inside, values, 0.0).sum(axis=1) * h / np.abs(d_axis)
        out[k] = (sums * np.linalg.norm(d * size, axis=1)).reshape(geometry.shape)
    return out


@pytest.mark.parametrize("device", DEVICES)
def test_joseph_matches_an_independent_plane_sampling_reference(device):
    rng = np.random.default_rng(8)
    g = random_geometry(rng, n=5, shape=(9, 11), distance=40.0)
    grid = VolumeGrid((10, 12, 9), (1.2, 0.8, 1.0), origin_mm=(-5.0, -3.0, -4.0))
    axes = set(np.argmax(np.abs((g.pixel_centres(0).reshape(-1, 3) - g.source[0]) / grid.voxel_size_mm), axis=1))
    for k in range(1, g.n_views):
        axes |= set(np.argmax(np.abs((g.pixel_centres(k).reshape(-1, 3) - g.source[k]) / grid.voxel_size_mm), axis=1))
    assert axes == {0, 1, 2}  # every plane axis is exercised
    x = rng.random(grid.shape).astype(np.float32)
    reference = _joseph_numpy(x, g, grid, 40)
    got = forward_project(x, g, grid, method="joseph", n_steps=40, device=device)
    assert np.abs(got - reference).max() <= 2e-6 * np.abs(reference).max()
    assert (reference > 0).mean() > 0.5  # most rays hit the volume
    # float16 copies: each voxel rounded to 11 significant bits, the weights exact
    half = forward_project(x, g, grid, method="joseph", n_steps=40, device=device, sampler="half")
    assert 0 < np.abs(half - reference).max() <= 5e-4 * np.abs(reference).max()
    # the quad copies hold the same values: the same sums to rounding
    quads = forward_project(x, g, grid, method="joseph", n_steps=40, device=device, sampler="quads")
    assert np.abs(quads - got).max() <= 1e-6 * np.abs(reference).max()
    half_quads = forward_project(x, g, grid, method="joseph", n_steps=40, device=device, sampler="half-quads")
    assert np.abs(half_quads - half).max() <= 1e-6 * np.abs(reference).max()
    # every other sample from the texture unit: exact software filtering on the CPU, 8-bit weights on CUDA
    for sampler, cpu_tol in (("texture-quads", 1e-5), ("texture-half-quads", 5e-4)):
        mixed = forward_project(x, g, grid, method="joseph", n_steps=40, device=device, sampler=sampler)
        assert np.abs(mixed - reference).max() <= (1e-2 if device != "cpu" else cpu_tol) * np.abs(reference).max()


@pytest.mark.parametrize("device", DEVICES)
def test_joseph_on_voxel_centre_planes(device):
    """n_steps="voxel-centres" (ASTRA's rule): the independent float64 sum on the centre planes
    of every axis, a matched pair (<A x, y> = <x, A^T y>), and closer than n_steps = n to the
    analytic line integrals of the Shepp-Logan phantom at the dissertation's proportions (the
    probe's problem at 64^3; benchmarks/probe_joseph_planes.py measured the centre rule 1.7 %
    closer there, 2.2-2.5 % from 128^3 on, ASTRA's margin at 512^3 2.3 %)."""
    from benchmarks.probe_joseph_planes import problem
    from kernels.joseph_projection import VOXEL_CENTRES
    from phantoms import shepp_logan_3d

    assert projectors._VOXEL_CENTRES == VOXEL_CENTRES
    rng = np.random.default_rng(8)
    g = random_geometry(rng, n=5, shape=(9, 11), distance=40.0)
    grid = VolumeGrid((10, 12, 9), (1.2, 0.8, 1.0), origin_mm=(-5.0, -3.0, -4.0))
    x = rng.random(grid.shape).astype(np.float32)
    reference = _joseph_numpy(x, g, grid, "voxel-centres")
    got = forward_project(x, g, grid, method="joseph", n_steps="voxel-centres", device=device)
    assert np.abs(got - reference).max() <= 2e-6 * np.abs(reference).max()
    assert np.abs(got - forward_project(x, g, grid, method="joseph", n_steps=10, device=device)).max() > \
        1e-3 * np.abs(reference).max()  # not the equal-step rule under another name
    y = rng.random((g.n_views, *g.shape)).astype(np.float32)
    back = backproject(y, g, grid, method="joseph", n_steps="voxel-centres", device=device)
    lhs, rhs = float(np.vdot(got.astype(np.float64), y)), float(np.vdot(x.astype(np.float64), back))
    assert abs(lhs - rhs) <= 1e-5 * abs(lhs)
    geometry, big = problem(64, 12)
    phantom = shepp_logan_3d(200.0)
    volume = phantom.voxelize(big, device=device)
    exact = phantom.line_integrals(geometry, device=device).astype(np.float64)

    def error(n_steps):
        p = forward_project(volume, geometry, big, method="joseph", n_steps=n_steps, device=device)
        return np.linalg.norm(p - exact) / np.linalg.norm(exact)

    centres, equal_steps = error("voxel-centres"), error(64)
    assert centres < 0.99 * equal_steps, (centres, equal_steps)
    with pytest.raises(ValueError, match="^n_steps: 'voxel-centres' is a rule of method='joseph', got method='raymarch'"):
        forward_project(x, g, grid, method="raymarch", n_steps="voxel-centres", device=device)
    with pytest.raises(ValueError, match=r"^n_steps: expected a positive integer or 'voxel-centres', got 'centres'"):
        forward_project(x, g, grid, method="joseph", n_steps="centres", device=device)


def test_joseph_finds_dominant_axes_that_only_a_few_pixels_have():
    """Directions (u - 5, 3.1, 0.77 v) k over a 161 x 11 detector: x dominates almost
    everywhere, y only for the pixels u = 2..8, |v| <= 4 and z only for u = 2..8 on the top and bottom rows,
    between the points of any coarse lattice (every 10th column).  Every pixel must be sampled
    on its own axis: the sums equal the per-ray reference, and the axes found are a superset of
    the per-pixel ones on random poses."""
    from cbct.projectors import _plane_axes

    k = 20.0
    g = Geometry.from_vectors([[0.0, 0.0, 0.0]], [[-5.0 * k, 3.1 * k, 0.0]], [[k, 0.0, 0.0]], [[0.0, 0.0, 0.77 * k]],
                              (11, 161))
    grid = VolumeGrid((60, 20, 40), 1.0, origin_mm=(-19.5, 20.5, -29.5))
    directions = np.abs(g.pixel_centres(0).reshape(-1, 3) - g.source[0])
    assert np.bincount(np.argmax(directions, axis=1), minlength=3).tolist() == [1771 - 63 - 14, 63, 14]
    assert _plane_axes(g, grid) == [0, 1, 2]
    x = np.random.default_rng(4).random(grid.shape).astype(np.float32)
    got = forward_project(x, g, grid, method="joseph", n_steps=50, device="cpu")
    reference = _joseph_numpy(x, g, grid, 50)
    few = np.argmax(directions, axis=1).reshape(g.shape) > 0
    assert reference[0][few].min() > 0  # those rays cross the volume
    assert np.abs(got - reference).max() <= 2e-6 * np.abs(reference).max()
    rng = np.random.default_rng(0)
    for _ in range(50):
        shape = tuple(int(n) for n in rng.integers(1, 12, 2))
        poses = random_geometry(rng, n=3, shape=shape, distance=float(rng.uniform(20, 80)))
        voxels = VolumeGrid((5, 6, 7), tuple(rng.uniform(0.5, 1.5, 3)))
        per_pixel = set()
        for view in range(poses.n_views):
            d = np.abs(poses.pixel_centres(view).reshape(-1, 3) - poses.source[view]) / voxels.voxel_size_mm
            per_pixel |= set(np.argmax(d, axis=1).tolist())
        assert per_pixel <= set(_plane_axes(poses, voxels))


def test_per_geometry_values_are_kept_only_for_the_same_geometry_object(monkeypatch):
    """The edge-index geometry and the plane axes are computed once per geometry object, grid
    and device, and again for a new geometry (even an equal one) or another grid; the results do
    not change."""
    calls = []
    compute = projectors._compute_edge_index_geometry
    monkeypatch.setattr(projectors, "_compute_edge_index_geometry",
                        lambda *args: calls.append(args[1:]) or compute(*args))
    rng = np.random.default_rng(3)
    grid = VolumeGrid((5, 6, 7), 1.0)
    g = random_geometry(rng, n=4, shape=(6, 5), distance=40.0)
    x = rng.random(grid.shape).astype(np.float32)
    first = forward_project(x, g, grid, device="cpu")
    np.testing.assert_array_equal(forward_project(x, g, grid, device="cpu"), first)
    backproject(first, g, grid, device="cpu")
    assert calls == [(grid, "cpu")]
    again = Geometry.from_vectors(g.source, g.detector, g.u, g.v, g.shape)  # equal, another object
    assert again == g
    np.testing.assert_array_equal(forward_project(x, again, grid, device="cpu"), first)
    other = VolumeGrid((5, 6, 7), 1.1)
    forward_project(x, g, other, device="cpu")
    assert calls == [(grid, "cpu"), (grid, "cpu"), (other, "cpu")]
    assert projectors._plane_axes(g, grid) == projectors._compute_plane_axes(g, grid)
    assert projectors._plane_axes(g, grid) is not projectors._plane_axes(g, grid)  # a fresh list each time


def test_joseph_equals_the_raymarch_for_face_to_face_rays_and_integrates_exactly():
    # a distant source looking along +x, its rays all inside the y/z faces' shadow: every ray
    # enters and leaves through the x faces, so the plane samples are the ray-marcher's
    grid = VolumeGrid((15, 13, 11), (1.0, 0.9, 1.1))
    far = 400.0
    g = Geometry.from_vectors([[-far, 0.3, -0.2]], [[far, 0.3, -0.2]], [[0.0, 0.9, 0.0]], [[0.0, 0.0, 0.8]], (7, 9))
    rng = np.random.default_rng(2)
    x = rng.random(grid.shape).astype(np.float32)
    march = forward_project(x, g, grid, method="raymarch", n_steps=48, device="cpu")
    joseph = forward_project(x, g, grid, method="joseph", n_steps=48, device="cpu")
    reference = _joseph_numpy(x, g, grid, 48)
    assert np.abs(joseph - reference).max() <= 1e-6 * reference.max()
    # the ray-marcher's float32 positions s + a d lose more to the distant source: 2.7e-6
    assert np.abs(march - reference).max() <= 1e-5 * reference.max()
    # a constant volume: the interpolant is c inside [0.5, n - 0.5] and ramps to 0 over the
    # outer half voxel, so an axis-parallel ray integrates c * n * voxel; with n + 1 = 12 and
    # 48 steps the ramps' kinks fall on step boundaries and the midpoint rule is exact
    axial = Geometry.from_vectors([[-far, 0.0, 0.0]], [[far, 0.0, 0.0]], [[0.0, 0.9, 0.0]], [[0.0, 0.0, 0.8]], (1, 1))
    ones = np.full(grid.shape, 0.25, dtype=np.float32)
    got = forward_project(ones, axial, grid, method="joseph", n_steps=48, device="cpu")
    assert got[0, 0, 0] == pytest.approx(0.25 * 11 * 1.0, rel=1e-6)  # nx = 11 voxels of 1.0 mm
    # on a circular scan (rays clipped by side faces too) both sums converge to the integral of
    # the interpolant: at 82 steps (2 per voxel) Joseph's planes are as close to a 4096-step
    # ray-march as the 82-step ray-march is (5.9e-4 and 7.7e-4 of the maximum)
    from scipy.ndimage import gaussian_filter

    ring = circular_geometry(np.linspace(0, 2 * np.pi, 6, endpoint=False), 600.0, 1000.0, 0.8, (40, 64))
    ring_grid = VolumeGrid(40, 0.5)
    smooth = gaussian_filter(rng.random(ring_grid.shape), 1.0).astype(np.float32)
    fine = forward_project(smooth, ring, ring_grid, method="raymarch", n_steps=4096, device="cpu")
    coarse = {m: forward_project(smooth, ring, ring_grid, method=m, n_steps=82, device="cpu") for m in ("raymarch", "joseph")}
    errors = {m: np.abs(p - fine).max() / fine.max() for m, p in coarse.items()}
    assert errors["joseph"] <= 1.2 * errors["raymarch"] and errors["raymarch"] < 2e-3, errors
    for kwargs, message in (({"step_mm": 0.5}, "step_mm: only meaningful with method='raymarch'"),
                            ({"sampler": "texture"}, "sampler: expected one of 'exact', .*'half-quads'.* with method='joseph'"),
                            ({"n_steps": 0}, "n_steps")):
        with pytest.raises(ValueError, match=message):
            forward_project(x, g, grid, method="joseph", device="cpu", **kwargs)


def test_device_filter_falls_back_to_the_host_when_its_kernels_fail(monkeypatch):
    from cbct.fdk import _DeviceFilter, _filter_chunk, trajectory_angles

    rng = np.random.default_rng(3)
    g = circle(np.linspace(0, 2 * np.pi, 4, endpoint=False))
    g = Geometry.from_vectors(g.source, g.detector, g.u, g.v, (6, 9))
    proj = rng.random((g.n_views, *g.shape)).astype(np.float32)
    angles = trajectory_angles(g)
    dev = _DeviceFilter(g, angles, "ram-lak", 1.0, "cpu")

    def broken(*args, **kwargs):
        raise RuntimeError("simulated compile failure")

    import importlib

    monkeypatch.setattr(dev, "_on_device", broken)
    # the failure is remembered per process: keep it out of the other tests
    monkeypatch.setattr(importlib.import_module("cbct.fdk"), "_FAILED_DEVICE_FILTERS", set())
    with pytest.warns(RuntimeWarning, match="filtering on the host"):
        out = dev(proj, 0, g.n_views).numpy()
    np.testing.assert_allclose(out[:, 1:-1, 1:-1], _filter_chunk(proj, g, 0, g.n_views, angles, "ram-lak", 1.0),
                               rtol=0, atol=1e-7)
    assert dev.fallback and np.all(out[:, 0] == 0)


# -- iterative reconstruction ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def explicit_system():
    """A tiny tilted-pose problem and its system matrix, column by column from unit volumes."""
    rng = np.random.default_rng(23)
    grid = VolumeGrid((5, 6, 4), (1.0, 0.9, 1.2))
    geometry = random_geometry(rng, n=6, shape=(7, 8), distance=30.0)
    n_vox = int(np.prod(grid.shape))
    columns = []
    for j in range(n_vox):
        unit = np.zeros(n_vox, dtype=np.float32)
        unit[j] = 1.0
        columns.append(forward_project(unit.reshape(grid.shape), geometry, grid, device="cpu").ravel())
    A = np.array(columns, dtype=np.float64).T
    truth = rng.uniform(0.0, 0.05, size=grid.shape)
    return grid, geometry, A, truth


def _reference_cgls(A, b, iterations):
    x = np.zeros(A.shape[1])
    r = b.copy()
    s = A.T @ r
    p, gamma = s.copy(), s @ s
    for _ in range(iterations):
        q = A @ p
        alpha = gamma / (q @ q)
        x += alpha * p
        r -= alpha * q
        s = A.T @ r
        gamma, old = s @ s, gamma
        p = s + gamma / old * p
    return x


def _reference_sirt(A, b, iterations, relaxation, lower=-np.inf, subsets=1, n_views=1):
    """SIRT (and OS-SIRT: view k in subset k mod subsets, one weight C = 1 / max over subsets
    of the subset's column sums) on an explicit matrix whose rows are view-major; returns x and
    ||b - A x_k||, k = 0..iterations."""
    rows = A.sum(axis=1)
    R = np.where(rows > 1e-6, 1.0 / np.where(rows > 1e-6, rows, 1.0), 0.0)
    view_of_row = np.repeat(np.arange(n_views), A.shape[0] // n_views)
    blocks = [view_of_row % subsets == s for s in range(subsets)]
    cols = np.max([A[mine].sum(axis=0) for mine in blocks], axis=0)
    C = np.where(cols > 1e-12, 1.0 / np.where(cols > 1e-12, cols, 1.0), 0.0)
    x = np.zeros(A.shape[1])
    norms = [np.linalg.norm(b)]
    for _ in range(iterations):
        for mine in blocks:
            x = np.maximum(x + relaxation * C * (A[mine].T @ (R[mine] * (b[mine] - A[mine] @ x))), lower)
        norms.append(np.linalg.norm(b - A @ x))
    return (x, np.array(norms)) if subsets > 1 else x


@pytest.mark.parametrize("device", DEVICES)
def test_cgls_and_sirt_match_textbook_iterations_on_the_explicit_matrix(explicit_system, device):
    from cbct.iterative import cgls, sirt

    grid, geometry, A, truth = explicit_system
    assert A.shape[0] > A.shape[1] and np.linalg.matrix_rank(A) < A.shape[1]  # some voxels unseen: min-norm matters
    rng = np.random.default_rng(5)
    b = A @ truth.ravel() + 0.01 * rng.normal(size=A.shape[0])  # noisy: no exact solution
    proj = b.reshape(geometry.n_views, *geometry.shape).astype(np.float32)
    for k in (1, 4, 12):
        x, norms = cgls(proj, geometry, grid, iterations=k, device=device)
        ref = _reference_cgls(A, b, k)
        np.testing.assert_allclose(x.ravel(), ref, rtol=0, atol=2e-4 * np.abs(ref).max())
        assert len(norms) == k + 1 and np.isclose(norms[-1], np.linalg.norm(b - A @ ref), rtol=1e-3)
    # run to convergence: the minimum-norm least-squares solution
    x, norms = cgls(proj, geometry, grid, iterations=400, tolerance=1e-5, device=device)
    best = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(x.ravel(), best, rtol=0, atol=1e-4 * np.abs(best).max())
    assert np.all(np.diff(norms) <= 1e-6 * norms[0]) and len(norms) < 401  # CGLS residuals never grow; stopped early
    for relaxation, lower in ((1.0, None), (1.7, 0.0)):
        x, norms = sirt(proj, geometry, grid, iterations=15, relaxation=relaxation, lower=lower, device=device)
        ref = _reference_sirt(A, b, 15, relaxation, -np.inf if lower is None else lower)
        np.testing.assert_allclose(x.ravel(), ref, rtol=0, atol=1e-5 * np.abs(ref).max())
        assert np.isclose(norms[-1], np.linalg.norm(b - A @ ref), rtol=1e-3)
        if lower is not None:
            assert x.min() >= 0.0
    # ordered subsets: 6 views in 2, 4 (uneven: 2+2+1+1) and 6 subsets; the same sequence of
    # updates as the textbook OS-SIRT
    for subsets in (2, 4, 6):
        x, norms = sirt(proj, geometry, grid, iterations=5, relaxation=0.9, lower=0.0, subsets=subsets, device=device)
        ref, ref_norms = _reference_sirt(A, b, 5, 0.9, 0.0, subsets=subsets, n_views=geometry.n_views)
        np.testing.assert_allclose(x.ravel(), ref, rtol=0, atol=1e-5 * np.abs(ref).max())
        np.testing.assert_allclose(norms, ref_norms, rtol=1e-4)
    # consistent data: one weight for all subsets keeps their cycle convergent (each subset's
    # own column sums, TIGRE's OS-SART weighting, diverges on this problem with 2 subsets:
    # the pass's iteration matrix has spectral radius 1.06), with 2, 3 and 6 subsets
    consistent = A @ truth.ravel()
    view_of_row = np.repeat(np.arange(geometry.n_views), A.shape[0] // geometry.n_views)
    rows = A.sum(axis=1)
    R = np.where(rows > 1e-6, 1.0 / np.where(rows > 1e-6, rows, 1.0), 0.0)
    own_pass = np.eye(A.shape[1])
    for s in range(2):
        mine = view_of_row % 2 == s
        own = A[mine].sum(axis=0)
        own = np.where(own > 1e-12, 1.0 / np.where(own > 1e-12, own, 1.0), 0.0)
        own_pass = (np.eye(A.shape[1]) - own[:, None] * (A[mine].T @ (R[mine][:, None] * A[mine]))) @ own_pass
    assert np.abs(np.linalg.eigvals(own_pass)).max() > 1.05
    for subsets in (2, 3, 6):
        norms = sirt(consistent.reshape(proj.shape).astype(np.float32), geometry, grid, iterations=120,
                     subsets=subsets, device=device).residual_norms
        assert norms[-1] < 1e-3 * norms[0]
    one = sirt(proj, geometry, grid, iterations=3, device=device).volume  # atomics on CUDA: to rounding
    np.testing.assert_allclose(sirt(proj, geometry, grid, iterations=3, subsets=1, device=device).volume, one, rtol=0,
                               atol=0 if device == "cpu" else 1e-6 * np.abs(one).max())
    for bad in (0, 7, 2.0, True):
        with pytest.raises(ValueError, match=r"subsets: expected an integer from 1 to the number of views \(6\)"):
            sirt(proj, geometry, grid, subsets=bad, device=device)


# numpy references for total variation: forward differences per mm (zero across the far faces),
# their transpose, and Chambolle and Pock's primal-dual method (a different algorithm from the
# library's FISTA + FGP) for min 0.5 ||A x - b||^2 + w TV(x) over a box
def _tv_gradient(x, h):
    g = np.zeros((3, *x.shape))
    for a in range(3):
        inner = [slice(None)] * 3
        inner[a] = slice(0, x.shape[a] - 1)
        g[a][tuple(inner)] = np.diff(x, axis=a) / h[a]
    return g


def _tv_gradient_transpose(q, h):
    out = np.zeros(q.shape[1:])
    for a in range(3):
        qa = np.moveaxis(q[a], a, 0).copy()
        qa[-1] = 0.0
        o = np.zeros_like(qa)
        o[1:] += qa[:-1]
        o[:-1] -= qa[:-1]
        out += np.moveaxis(o, 0, a) / h[a]
    return out


def _tv(x, h):
    return np.sqrt((_tv_gradient(x, h) ** 2).sum(axis=0)).sum()


def _chambolle_pock(A, b, shape, w, iterations, h, lower=-np.inf, upper=np.inf):
    """A None: denoising (A = identity)."""
    norm = 1.0 if A is None else np.linalg.norm(A, 2)
    tau = sigma = 0.99 / np.sqrt(norm**2 + 4 * np.sum(1.0 / np.asarray(h) ** 2))
    apply = (lambda v: v.ravel()) if A is None else (lambda v: A @ v.ravel())
    transpose = (lambda y: y.reshape(shape)) if A is None else (lambda y: (A.T @ y).reshape(shape))
    x = np.zeros(shape)
    xb, y1, y2 = x.copy(), np.zeros(b.size), np.zeros((3, *shape))
    for _ in range(iterations):
        y1 = (y1 + sigma * apply(xb) - sigma * b.ravel()) / (1 + sigma)
        y2 = y2 + sigma * _tv_gradient(xb, h)
        y2 /= np.maximum(1.0, np.sqrt((y2**2).sum(axis=0)) / w)
        x_new = np.clip(x - tau * (transpose(y1) + _tv_gradient_transpose(y2, h)), lower, upper)
        xb, x = 2 * x_new - x, x_new
    return x


@pytest.mark.parametrize("device", DEVICES)
def test_tv_denoise_and_fista_tv_reach_the_optimum(explicit_system, device):
    """TV denoising: a step along x, constant across y and z, stays a step whose levels move
    together by w / (h n) for n voxels on a side (the 1-D solution); a random volume in a box
    matches Chambolle-Pock's solution.  FISTA-TV on the explicit system reaches Chambolle-Pock's
    optimum of 0.5 ||A x - b||^2 + w TV(x), x >= 0."""
    from cbct.iterative import fista_tv, tv_denoise

    grid = VolumeGrid((3, 4, 10), (0.8, 1.1, 1.3))
    step = np.zeros(grid.shape, np.float32)
    step[..., 6:] = 1.0
    x = tv_denoise(step, 0.3, grid=grid, iterations=3000, device=device)
    hx = grid.voxel_size_mm[0]
    np.testing.assert_allclose(x[..., :6], 0.3 / (hx * 6), atol=1e-5)
    np.testing.assert_allclose(x[..., 6:], 1.0 - 0.3 / (hx * 4), atol=1e-5)
    rng = np.random.default_rng(8)
    box = VolumeGrid((4, 5, 6), (1.3, 0.8, 1.0))
    h = box.voxel_size_mm[::-1]  # per numpy axis (z, y, x)
    noisy = rng.random(box.shape)
    got = tv_denoise(noisy.astype(np.float32), 0.2, grid=box, iterations=1500, lower=0.2, upper=0.8, device=device)
    assert got.min() >= 0.2 and got.max() <= 0.8
    reference = _chambolle_pock(None, noisy, box.shape, 0.2, 6000, h, lower=0.2, upper=0.8)
    objective = lambda v: 0.5 * np.sum((v - noisy) ** 2) + 0.2 * _tv(v, h)  # noqa: E731
    assert objective(got) <= objective(reference) * (1 + 1e-6)
    np.testing.assert_allclose(got, reference, atol=2e-3)

    grid, geometry, A, truth = explicit_system
    b = A @ truth.ravel() + 0.01 * np.random.default_rng(5).normal(size=A.shape[0])
    h, w = grid.voxel_size_mm[::-1], 0.05
    reference = _chambolle_pock(A, b, grid.shape, w, 8000, h, lower=0.0)
    objective = lambda v: 0.5 * np.sum((A @ v.ravel() - b) ** 2) + w * _tv(v, h)  # noqa: E731
    x, norms = fista_tv(b.reshape(geometry.n_views, *geometry.shape).astype(np.float32), geometry, grid, tv_weight=w,
                        iterations=300, lower=0.0, device=device)
    assert x.min() >= 0.0 and len(norms) == 301
    assert objective(x) <= objective(reference) * (1 + 1e-6)
    np.testing.assert_allclose(x, reference, rtol=0, atol=1e-3 * np.abs(reference).max())
    assert np.isclose(norms[-1], np.linalg.norm(A @ x.ravel() - b), rtol=1e-4)
    for call, message in ((lambda: fista_tv(b.reshape(6, 7, 8), geometry, grid, tv_weight=-1.0), "tv_weight: expected a non-negative"),
                          (lambda: fista_tv(b.reshape(6, 7, 8), geometry, grid, tv_weight=0.1, tv_iterations=0),
                           "tv_iterations: expected an integer >= 1"),
                          (lambda: tv_denoise(np.zeros((4, 4)), 0.1), r"volume: expected a 3-D array \(nz, ny, nx\)")):
        with pytest.raises(ValueError, match=message):
            call()


@pytest.mark.parametrize("device", DEVICES)
def test_projector_object_applies_the_pair_and_drives_scipy_solvers(explicit_system, device):
    """cbct.Projector: the same numbers as the functions, A.T its transpose, and as a scipy
    LinearOperator LSQR reaches the minimum-norm least-squares solution of the explicit matrix."""
    from scipy.sparse.linalg import lsqr

    grid, geometry, A, truth = explicit_system
    op = cbct.Projector(geometry, grid, device=device)
    rng = np.random.default_rng(6)
    x = rng.random(grid.shape).astype(np.float32)
    y = rng.normal(size=op.range_shape).astype(np.float32)
    assert op.domain_shape == grid.shape and op.range_shape == (geometry.n_views, *geometry.shape)
    np.testing.assert_array_equal(op(x), forward_project(x, geometry, grid, device=device))
    # (on CUDA the adjoint's atomic adds come in any order: equal to rounding, not bit for bit)
    expected_t = backproject(y, geometry, grid, device=device)
    np.testing.assert_allclose(op.T(y), expected_t, rtol=0, atol=0 if device == "cpu" else 1e-6 * np.abs(expected_t).max())
    assert op.T.T is op and op.T.domain_shape == op.range_shape
    np.testing.assert_array_equal(op[1::2](x), op(x)[1::2])  # the pair for a subset of the views
    assert op[[0, 3]].range_shape == (2, *geometry.shape) and op[[0, 3]].method == op.method
    np.testing.assert_allclose(op(x).ravel(), A @ x.ravel(), rtol=0, atol=1e-5 * np.abs(A @ x.ravel()).max())
    b = A @ truth.ravel() + 0.01 * rng.normal(size=A.shape[0])
    solution = lsqr(op.as_linear_operator(), b.astype(np.float32), atol=1e-7, btol=1e-7, iter_lim=500)[0]
    best = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(solution, best, rtol=0, atol=2e-3 * np.abs(best).max())
    joseph = cbct.Projector(geometry, grid, method="joseph", n_steps=14, device=device)
    np.testing.assert_array_equal(joseph(x), forward_project(x, geometry, grid, method="joseph", n_steps=14,
                                                             device=device))
    assert "method='joseph', n_steps=14" in repr(joseph)
    with pytest.raises(ValueError, match="method: expected one of 'siddon', 'joseph' .*got 'raymarch'"):
        cbct.Projector(geometry, grid, method="raymarch")
    with pytest.raises(ValueError, match="n_steps: only meaningful"):
        cbct.Projector(geometry, grid, n_steps=10)


def test_iterative_reconstruction_of_few_views_and_bad_input():
    """Consistent data from 30 views: SIRT with non-negativity and CGLS both approach the
    phantom (FDK's streaks need many more views), and bad arguments name themselves."""
    from cbct.iterative import cgls, sirt

    grid = VolumeGrid(16, 1.0)
    geometry = circular_geometry(np.linspace(0, 2 * np.pi, 30, endpoint=False), 100.0, 150.0, 1.5, (16, 20))
    z, y, x = np.meshgrid(*grid.axes_mm()[::-1], indexing="ij")
    phantom = np.where(x**2 + y**2 + z**2 < 6**2, 0.02, 0.0).astype(np.float32)
    phantom[(x - 2) ** 2 + y**2 + z**2 < 2**2] = 0.04
    b = forward_project(phantom, geometry, grid, device="cpu")
    seen = []
    vol, norms = sirt(b, geometry, grid, iterations=60, lower=0.0, device="cpu", callback=lambda k, v, r: seen.append((k, r)))
    assert [k for k, _ in seen] == list(range(1, 61)) and np.allclose([r for _, r in seen], norms[1:])
    snapshots = []
    sirt(b, geometry, grid, iterations=2, device="cpu", callback=lambda k, v, r: snapshots.append(v))
    assert not np.array_equal(snapshots[0], snapshots[1])  # each call gets its own copy, not a live view
    assert norms[-1] < 0.02 * norms[0] and vol.min() >= 0
    assert np.abs(vol - phantom).mean() < 0.1 * np.abs(phantom).mean()
    vol2, norms2 = cgls(b, geometry, grid, iterations=30, x0=vol, device="cpu")
    assert norms2[-1] < norms[-1] and np.abs(vol2 - phantom).mean() < np.abs(vol - phantom).mean()
    assert cbct.sirt is sirt and cbct.cgls is cgls
    for kwargs, name in (({"iterations": -1}, "iterations"), ({"relaxation": 2.0}, "relaxation"),
                         ({"lower": 1.0, "upper": 0.0}, "lower, upper"), ({"x0": np.zeros((3, 3, 3))}, "x0")):
        with pytest.raises(ValueError, match=name):
            sirt(b, geometry, grid, device="cpu", **kwargs)
    with pytest.raises(ValueError, match="projections"):
        cgls(b[:5], geometry, grid, device="cpu")
    with pytest.raises(ValueError, match="tolerance"):
        cgls(b, geometry, grid, tolerance=-1.0, device="cpu")


def test_iterative_bad_input_is_named_before_any_iteration():
    """A NaN-holding wp.array gave SIRT a volume of 3.4e38 and CGLS NaN; lower=inf or 1e39 the
    same; a non-callable callback a TypeError after the first update; '1' and True passed as
    numbers; float64 beyond float32's range a RuntimeWarning and a misleading NaN message."""
    import warp as wp

    from cbct.iterative import cgls, sirt

    grid = VolumeGrid(6, 1.0)
    geometry = circular_geometry(np.linspace(0, 2 * np.pi, 8, endpoint=False), 100.0, 150.0, 1.5, (6, 8))
    b = forward_project(np.full(grid.shape, 0.02, np.float32), geometry, grid, device="cpu")
    holed = b.copy()
    holed[3, 2, 4] = np.nan
    huge = b.astype(np.float64)
    huge[3, 2, 4] = 1e39
    calls = []

    def expect(message, method, *args, **kwargs):
        calls.clear()
        with pytest.raises(ValueError, match=message):
            method(*args, device="cpu", callback=lambda k, v, r: calls.append(k), **kwargs)
        assert calls == []  # rejected before the first update

    for method in (sirt, cgls):
        expect(r"^projections: contains non-finite values \(NaN or Inf\)$", method,
               wp.array(holed, dtype=wp.float32, device="cpu"), geometry, grid)
        expect(r"^x0: contains non-finite values \(NaN or Inf\)$", method, b, geometry, grid,
               x0=wp.array(np.full(grid.shape, np.inf, np.float32), device="cpu"))
        expect(r"^projections: has values beyond float32's range \(\|x\| <= 3\.4e38\), up to 1e\+39$", method,
               huge, geometry, grid)
        expect(r"^projections: expected a real-valued array of shape \(8, 6, 8\) .*, got 'proj\.raw'$", method,
               "proj.raw", geometry, grid)
        with pytest.raises(ValueError, match=r"^callback: expected a callable callback\(k, volume, residual_norm\) or None, got 5$"):
            method(b, geometry, grid, device="cpu", callback=5)
    for kwargs, message in (
        ({"lower": np.inf}, r"^lower: expected a number within float32's range \(\|x\| <= 3\.4e38\) or None, got inf$"),
        ({"upper": -1e39}, r"^upper: expected a number within float32's range"),
        ({"lower": "0"}, r"^lower: expected a number or None, got '0'$"),
        ({"upper": True}, r"^upper: expected a number or None, got True$"),
        ({"relaxation": "1"}, r"^relaxation: expected a number in \(0, 2\), got '1'$"),
    ):
        expect(message, sirt, b, geometry, grid, **kwargs)
    expect(r"^tolerance: expected a non-negative number, got True$", cgls, b, geometry, grid, tolerance=True)
    # what stays accepted: numpy scalars, explicit infinite bounds, integer projections
    vol, norms = sirt(b, geometry, grid, iterations=3, lower=np.float32(0.0), upper=np.inf, device="cpu")
    ref, ref_norms = sirt(b, geometry, grid, iterations=3, lower=0.0, device="cpu")
    assert np.array_equal(vol, ref) and np.array_equal(norms, ref_norms)
    zero, zero_norms = cgls(np.zeros(b.shape, np.int32), geometry, grid, iterations=3, device="cpu")
    assert not zero.any() and zero_norms.tolist() == [0.0]  # A^T b = 0: nothing to fit


def test_streaming_plans_book_the_quad_stacks():
    """The streaming planner books the quad kernels' copy of each view chunk: 8 bytes per quad
    for "half", 16 for the float32 quads that "columns" runs on CUDA, nothing for the CPU's
    column kernel; with the stack in memory, a budget with room for a few views' quads gives
    a chunk of that many views (the CPU's columns take the whole stack at once)."""
    from cbct import streaming
    from cbct.streaming import _kernel_copy_bytes, plan_fdk

    quads = 18 * 24  # (nv + 1) x (nu + 1)
    assert [_kernel_copy_bytes(k, d, 17, 23) for k, d in (("half", "cpu"), ("columns", "cpu"), ("half", "cuda"),
                                                           ("columns", "cuda"), ("voxel", "cuda"))] == \
        [8 * quads, 0, 8 * quads, 16 * quads, 0]
    g = random_geometry(np.random.default_rng(7), n=40, shape=(17, 23), distance=70.0)
    grid = VolumeGrid((13, 11, 12), 1.0)
    roomy = plan_fdk(g, grid, memory_bytes="1GB", device="cpu", backprojector="half")
    assert roomy.store == "host" and roomy.backprojection_chunk == 40
    # what stays resident: the fixed allowance, the filtered stack and the returned volume
    resident = (streaming._FIXED_BYTES + streaming._PER_VIEW_FIXED_BYTES * 40 + 40 * 19 * 25 * 4
                + grid.n_voxels * 4)
    for views in (12, 13, 30):
        budget = resident + views * 8 * quads + 5
        plan = plan_fdk(g, grid, memory_bytes=budget, device="cpu", backprojector="half")
        assert plan.store == "host" and plan.backprojection_chunk == views
        assert max(plan.estimated_peak.values()) <= budget
        assert plan_fdk(g, grid, memory_bytes=budget, device="cpu", backprojector="columns").backprojection_chunk == 40


@pytest.mark.parametrize("device", DEVICES)
def test_raymarch_step_length_sampling(device):
    """step_mm: each ray takes ceil(chord / step_mm) steps over its support chord.  The
    axis-aligned central ray's chord through the support is (nx + 1) voxels, so a step a hair
    longer than a fifth of it gives exactly the 5-step sum there; fine steps agree with fine
    n_steps everywhere; the streaming path's slabs add up to the same bits; bad arguments name
    themselves."""
    from cbct.streaming import forward_project_streaming

    grid = VolumeGrid((9, 10, 12), (1.0, 1.1, 0.9))
    z, y, x = np.meshgrid(*grid.axes_mm()[::-1], indexing="ij")
    vol = np.exp(-(x**2 + y**2 + z**2) / 20.0).astype(np.float32)
    g = circular_geometry([0.0], 60.0, 100.0, 0.7, (9, 11))  # odd: the centre pixel's ray is the x axis
    chord_mm = (grid.nx + 1) * grid.voxel_size_mm[0]  # (x, y, z) order
    five = forward_project(vol, g, grid, method="raymarch", n_steps=5, device="cpu")
    stepped = forward_project(vol, g, grid, method="raymarch", step_mm=chord_mm / 5 * 1.0001, device="cpu")
    assert stepped[0, 4, 5] == pytest.approx(five[0, 4, 5], rel=1e-6)
    six = forward_project(vol, g, grid, method="raymarch", step_mm=chord_mm / 5 * 0.9999, device="cpu")
    assert six[0, 4, 5] == pytest.approx(forward_project(vol, g, grid, method="raymarch", n_steps=6, device="cpu")[0, 4, 5], rel=1e-6)
    ring = circular_geometry(np.linspace(0, 2 * np.pi, 7, endpoint=False), 60.0, 100.0, 1.2, (14, 18))
    fine = forward_project(vol, ring, grid, method="raymarch", n_steps=3000, device="cpu")
    for sampler in ("exact", "texture"):
        got = forward_project(vol, ring, grid, method="raymarch", step_mm=0.02, sampler=sampler, device=device)
        tol = 5e-3 if (sampler == "texture" and device != "cpu") else 1e-4  # 8-bit texture weights on CUDA
        assert np.abs(got - fine).max() <= tol * fine.max(), (device, sampler)
    whole = forward_project(vol, ring, grid, method="raymarch", step_mm=0.3, device="cpu")
    stats = {}
    streamed = forward_project_streaming(np.asfortranarray(vol), ring, grid, method="raymarch", step_mm=0.3,
                                         memory_bytes=280_000, device="cpu", stats=stats)  # not in place: slabs
    assert len(stats["plan"]["slabs"]) >= 2 and np.array_equal(streamed, whole)
    for kwargs, message in (({"step_mm": 0.0}, "step_mm"), ({"step_mm": 0.5, "n_steps": 10}, "not both"),
                            ({"step_mm": float("nan")}, "step_mm")):
        with pytest.raises(ValueError, match=message):
            forward_project(vol, ring, grid, method="raymarch", device="cpu", **kwargs)
    with pytest.raises(ValueError, match="step_mm: only meaningful"):
        forward_project(vol, ring, grid, method="siddon", step_mm=0.5, device="cpu")
