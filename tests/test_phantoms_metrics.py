"""Phantoms (analytic line integrals, voxelisation, sine MTF phantom) and image metrics.

Truths used: closed-form chords of balls and cylinders, numerical integration of the
voxelised phantom along rays (scipy map_coordinates), the analytic ellipsoid volume 4/3 pi abc,
scipy's Euler-angle rotations, hand-computed metric values, the Gaussian MTF
exp(-2 pi^2 sigma^2 f^2) with scipy.ndimage.gaussian_filter, brute-force projection for the
field-of-view mask, and for the projection noise the exact mean and variance of -log(counts)
over scipy's Poisson pmf (with Gauss-Hermite quadrature for the electronic noise), the normal
cdf at the photon-starvation clamp, and the sampling distribution of means and variances.
"""

import json

import numpy as np
import pytest
from scipy import ndimage, stats
from scipy.spatial.transform import Rotation

import cbct
import cbct.metrics as metrics
import phantoms
from cbct.device import cuda_available
from cbct.geometry import Geometry, VolumeGrid, circular_geometry, rotation_matrix
from phantoms import Cylinder, Ellipsoid, EllipsoidPhantom

from _helpers import write_circular_scan

DEVICES = ["cpu"] + (["cuda"] if cuda_available() else [])


def _random_geometry(rng, n_views=3, shape=(7, 9), sid=400.0, sdd=700.0, pitch=(6.0, 6.0)):
    """Arbitrary poses about the origin: random source directions, slightly tilted detectors."""
    dirs = rng.normal(size=(n_views, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    a = np.cross(dirs, rng.normal(size=(n_views, 3)))
    a /= np.linalg.norm(a, axis=1)[:, None]
    b = np.cross(dirs, a)
    source = sid * dirs + rng.normal(scale=5, size=(n_views, 3))
    detector = -(sdd - sid) * dirs + rng.normal(scale=5, size=(n_views, 3))
    u = pitch[0] * (a + 0.05 * rng.normal(size=(n_views, 3)))
    v = pitch[1] * (b + 0.05 * rng.normal(size=(n_views, 3)))
    return Geometry.from_vectors(source, detector, u, v, shape)


def _rays(geometry):
    """Sources (n, 3) and pixel centres (n, nv, nu, 3) in float64, per the Geometry definition."""
    pix = np.stack([geometry.pixel_centres(k) for k in range(geometry.n_views)])
    return geometry.source, pix


def _ball_chords(geometry, centre, radius):
    """Closed form: 2 sqrt(R^2 - d^2) with d the distance from the centre to each ray's line."""
    s, pix = _rays(geometry)
    d = pix - s[:, None, None, :]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    w = np.asarray(centre) - s[:, None, None, :]
    along = np.einsum("...i,...i->...", w, d)
    dist2 = np.einsum("...i,...i->...", w, w) - along**2
    return 2.0 * np.sqrt(np.clip(radius**2 - dist2, 0.0, None))


# ---------------------------------------------------------------------------------------------
# exact line integrals
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
def test_ball_line_integrals_match_closed_form_chords(device):
    radius, mu = 30.0, 0.02
    centre = (5.0, -8.0, 3.0)
    geometry = _random_geometry(np.random.default_rng(1), n_views=4, shape=(15, 17), pitch=(5.0, 5.0))
    got = phantoms.ball(radius, mu, centre).line_integrals(geometry, device=device)
    assert got.shape == (4, 15, 17) and got.dtype == np.float32
    want = mu * _ball_chords(geometry, centre, radius)
    assert want.max() > 1.9 * radius * mu  # some rays pass near the centre
    np.testing.assert_allclose(got, want, atol=2e-4 * 2 * radius * mu)


@pytest.mark.parametrize("device", DEVICES)
def test_ray_through_ball_centre_is_2_r_mu(device):
    # odd detector: the central pixel's ray passes through the isocentre
    geometry = circular_geometry(np.deg2rad([0.0, 37.0, 181.0]), 647.7, 1168.4, (0.388, 0.776), (5, 7))
    got = phantoms.ball(40.0, 0.7).line_integrals(geometry, device=device)
    np.testing.assert_allclose(got[:, 2, 3], 2 * 40.0 * 0.7, rtol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_cylinder_chords_axial_radial_and_oblique(device):
    r, h, mu = 20.0, 50.0, 0.5
    cyl = phantoms.cylinder(r, h, mu)  # axis +z, centred at the origin
    # a ray along the axis: the full height
    axial = Geometry.from_vectors((0, 0, 500.0), (0, 0, -300.0), (1.0, 0, 0), (0, 1.0, 0), (1, 1))
    np.testing.assert_allclose(cyl.line_integrals(axial, device=device)[0, 0, 0], h * mu, rtol=1e-6)
    # rays perpendicular to the axis at height z: 2 sqrt(r^2 - y^2) while |z| < h/2, else 0
    side = Geometry.from_vectors((500.0, 0, 0), (-300.0, 0, 0), (0, 3.0, 0), (0, 0, 3.0), (31, 13))
    got = cyl.line_integrals(side, device=device)[0]
    # closed form per ray (float64 textbook quadratic): the circle's t-interval, clipped by the
    # end planes' t-interval
    s, pix = _rays(side)
    d = pix[0] - s[0]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (s[0, 0] * d[..., 0] + s[0, 1] * d[..., 1])
    c = s[0, 0] ** 2 + s[0, 1] ** 2 - r * r
    root = np.sqrt(np.clip(b * b - 4 * a * c, 0, None))
    t_in, t_out = (-b - root) / (2 * a), (-b + root) / (2 * a)
    with np.errstate(divide="ignore"):  # the centre row is horizontal: an unbounded slab (+-inf)
        tz = np.stack([(-h / 2 - s[0, 2]) / d[..., 2], (h / 2 - s[0, 2]) / d[..., 2]])
    t_lo = np.maximum(t_in, tz.min(axis=0))
    t_hi = np.minimum(t_out, tz.max(axis=0))
    closed = mu * np.clip(t_hi - t_lo, 0, None) * np.linalg.norm(d, axis=-1)
    np.testing.assert_allclose(got, closed, atol=1e-4)
    # the central row is exactly horizontal: the ray from (500, 0, 0) to (-300, y_det, 0) passes
    # the axis at distance 500 |y_det| / sqrt(800^2 + y_det^2); chord 2 sqrt(r^2 - dist^2)
    y_det = 3.0 * (np.arange(13) - 6)
    dist = 500.0 * np.abs(y_det) / np.hypot(800.0, y_det)
    np.testing.assert_allclose(got[15], mu * 2 * np.sqrt(np.clip(r * r - dist**2, 0, None)), atol=1e-4)
    # rows whose rays pass above or below the end planes (|z| > 25 mm at x = +-20) see nothing
    z_at_cylinder = 3.0 * (np.arange(31) - 15) * (500.0 - 20.0) / 800.0
    assert np.all(got[np.abs(z_at_cylinder) > h / 2] == 0) and np.sum(np.abs(z_at_cylinder) > h / 2) >= 4


@pytest.mark.parametrize("device", DEVICES)
def test_line_integrals_follow_geometry_pixel_convention(device):
    # a small ball at a world point that projects onto pixel (row 3, col 6) by the 3x4 matrix
    geometry = _random_geometry(np.random.default_rng(5), n_views=1, shape=(9, 11), pitch=(2.0, 3.0))
    P = geometry.to_matrices()[0]
    src, pix = _rays(geometry)
    point = src[0] + 0.55 * (pix[0, 3, 6] - src[0])
    h = P @ np.append(point, 1.0)
    np.testing.assert_allclose(h[:2] / h[2], [6.0, 3.0], atol=1e-9)
    img = phantoms.ball(0.9, 1.0, point).line_integrals(geometry, device=device)[0]
    assert np.unravel_index(np.argmax(img), img.shape) == (3, 6)
    np.testing.assert_allclose(img[3, 6], 1.8, rtol=1e-5)


def test_transformed_and_scaled_phantoms_are_consistent():
    rng = np.random.default_rng(2)
    phantom = EllipsoidPhantom(
        [
            Ellipsoid((3.0, -4.0, 2.0), (30.0, 18.0, 12.0), (0.3, 0.7, -0.2), 1.0),
            Cylinder((-5.0, 6.0, 0.0), (9.0, 14.0, 20.0), (1.1, -0.4, 0.5), 0.5),
        ]
    )
    geometry = _random_geometry(rng, n_views=3, shape=(9, 11), pitch=(8.0, 8.0))
    base = phantom.line_integrals(geometry, device="cpu")
    assert base.max() > 10
    # moving phantom and scanner together changes nothing
    R = rotation_matrix((1.0, 2.0, -0.5), 0.9)
    t = np.array([7.0, -3.0, 11.0])
    moved = phantom.transformed(R, t).line_integrals(geometry.transformed(R, t), device="cpu")
    np.testing.assert_allclose(moved, base, atol=2e-4 * base.max())
    # scaling phantom and scanner by k scales every path length by k
    k = 1.7
    scaled_geometry = Geometry.from_vectors(k * geometry.source, k * geometry.detector, k * geometry.u, k * geometry.v, geometry.shape)
    scaled = phantom.scaled(k).line_integrals(scaled_geometry, device="cpu")
    np.testing.assert_allclose(scaled, k * base, atol=2e-4 * k * base.max())


def _mixed_phantom():
    """Overlapping rotated ellipsoid, tilted elliptic cylinder and a ball (densities add)."""
    return EllipsoidPhantom(
        [
            Ellipsoid((0.0, 0.0, 0.0), (22.0, 15.0, 11.0), (0.4, 0.9, 0.2), 1.0),
            Cylinder((4.0, -3.0, 1.0), (7.0, 9.0, 14.0), (0.0, 1.0, 0.3), 0.6),
            Ellipsoid((-5.0, 4.0, 0.0), (14.0, 14.0, 14.0), None, -0.4),
        ]
    )


def _ray_pairs(geometry):
    src, pix = _rays(geometry)
    return np.repeat(src, geometry.nv * geometry.nu, axis=0), pix.reshape(-1, 3)


def test_line_integrals_match_riemann_sums_of_point_membership():
    # the numpy point-in-primitive test is independent of the chord maths in the kernel
    phantom = _mixed_phantom()
    geometry = _random_geometry(np.random.default_rng(7), n_views=6, shape=(5, 5), pitch=(4.0, 4.0))
    exact = phantom.line_integrals(geometry, device="cpu").ravel()
    starts, ends = _ray_pairs(geometry)
    t = (np.arange(20000) + 0.5) / 20000  # 0.035 mm steps along the ~700 mm rays
    numeric = np.array([phantom.density_at(a + t[:, None] * (b - a)).mean() * np.linalg.norm(b - a) for a, b in zip(starts, ends)])
    assert np.abs(exact).max() > 20
    np.testing.assert_allclose(exact, numeric, atol=2e-3 * np.abs(exact).max())


def test_line_integrals_match_numerical_integration_of_fine_voxel_model():
    phantom = _mixed_phantom()
    lo, hi = phantom.bounds_mm
    voxel = 0.25
    shape = tuple(int(np.ceil((hi[k] - lo[k]) / voxel)) + 4 for k in (2, 1, 0))
    grid = VolumeGrid(shape, voxel, origin_mm=tuple(lo - 2 * voxel))
    volume = phantom.voxelize(grid, supersample=4, device="cpu")
    geometry = _random_geometry(np.random.default_rng(8), n_views=6, shape=(5, 5), pitch=(4.0, 4.0))
    exact = phantom.line_integrals(geometry, device="cpu").ravel()
    starts, ends = _ray_pairs(geometry)
    # integrate trilinearly interpolated voxels along each ray, steps of a tenth of a voxel
    blo, bhi = grid.bounds_mm
    numeric = np.empty(len(ends))
    for k in range(len(ends)):  # loop over the 150 rays; each is vectorised along the ray
        d = ends[k] - starts[k]
        length = np.linalg.norm(d)
        with np.errstate(divide="ignore"):
            ta, tb = (blo - starts[k]) / d, (bhi - starts[k]) / d
        t0, t1 = np.max(np.minimum(ta, tb)), np.min(np.maximum(ta, tb))
        n = max(2, int((t1 - t0) * length / (voxel / 10)))
        t = t0 + (np.arange(n) + 0.5) * (t1 - t0) / n
        idx = grid.world_to_index(starts[k] + t[:, None] * d)
        vals = ndimage.map_coordinates(volume, idx[:, ::-1].T, order=1, mode="constant")
        numeric[k] = vals.sum() * (t1 - t0) * length / n
    # A voxel model cannot match every single ray: one that grazes a surface, or runs along the
    # cylinder's flat end through partial-volume voxels, is off by O(voxel / chord).  So: the
    # bundle within 0.5 % (L2), and most rays through the bulk within 0.5 % each.
    assert np.linalg.norm(numeric - exact) <= 5e-3 * np.linalg.norm(exact)
    bulk = np.abs(exact) > 0.5 * np.abs(exact).max()
    assert bulk.sum() >= 60
    rel = np.abs(numeric[bulk] - exact[bulk]) / np.abs(exact[bulk])
    assert np.median(rel) <= 2e-3 and np.mean(rel <= 5e-3) >= 0.9, (np.median(rel), np.mean(rel <= 5e-3))
    # total projected mass agrees tightly
    assert numeric.sum() == pytest.approx(exact.sum(), rel=2e-3)


def test_exact_line_integrals_agree_with_siddon_through_the_voxel_model():
    # a second implementation: cbct.forward_project (Siddon) through the voxelised phantom; the
    # voxel model converges to the analytic one, so the bundle agrees to its discretisation error
    forward_project = pytest.importorskip("cbct.projectors").forward_project
    phantom = _mixed_phantom()
    lo, hi = phantom.bounds_mm
    voxel = 0.25
    shape = tuple(int(np.ceil((hi[k] - lo[k]) / voxel)) + 4 for k in (2, 1, 0))
    grid = VolumeGrid(shape, voxel, origin_mm=tuple(lo - 2 * voxel))
    geometry = _random_geometry(np.random.default_rng(3), n_views=4, shape=(24, 24), pitch=(2.0, 2.0))
    exact = phantom.line_integrals(geometry, device="cpu")
    siddon = forward_project(phantom.voxelize(grid, supersample=4, device="cpu"), geometry, grid, device="cpu")
    assert np.linalg.norm(siddon - exact) <= 0.01 * np.linalg.norm(exact)
    assert siddon.sum() == pytest.approx(exact.sum(), rel=1e-3)


def test_progress_is_reported():
    calls = []
    geometry = circular_geometry(np.linspace(0, np.pi, 5), 500, 900, 2.0, (3, 4))
    phantoms.ball(10.0).line_integrals(geometry, device="cpu", progress=lambda done, total: calls.append((done, total)))
    assert calls and calls[-1] == (5, 5) and all(a <= b for (a, _), (b, _) in zip(calls, calls[1:]))


# ---------------------------------------------------------------------------------------------
# voxelisation, Shepp-Logan
# ---------------------------------------------------------------------------------------------


def test_euler_convention_matches_scipy_intrinsic_zxz():
    angles = (0.3, -1.1, 2.0)
    np.testing.assert_allclose(phantoms.euler_zxz(*angles), Rotation.from_euler("ZXZ", angles).as_matrix(), atol=1e-12)
    e = Ellipsoid((0, 0, 0), (1, 2, 3), angles)
    np.testing.assert_allclose(e.rotation, Rotation.from_euler("ZXZ", angles).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("index", range(10))
def test_shepp_logan_ellipsoid_volumes_from_voxel_counts(index):
    sl = phantoms.shepp_logan_3d(fov_mm=120.0)
    e = sl[index]
    one = EllipsoidPhantom([Ellipsoid(e.centre_mm, e.semi_axes_mm, e.rotation, 1.0)])
    voxel = min(e.semi_axes_mm) / 6.0
    lo, hi = one.bounds_mm
    shape = tuple(int(np.ceil((hi[k] - lo[k]) / voxel)) + 4 for k in (2, 1, 0))
    grid = VolumeGrid(shape, voxel, origin_mm=tuple(lo - 2 * voxel))
    vol = one.voxelize(grid, supersample=4, device="cpu")
    a, b, c = e.semi_axes_mm
    np.testing.assert_allclose(vol.sum() * voxel**3, 4 / 3 * np.pi * a * b * c, rtol=0.01)
    assert vol.min() >= 0 and vol.max() <= 1.0 + 1e-6
    assert vol[0].max() == 0 and vol[-1].max() == 0  # the margin stays empty


def test_shepp_logan_voxel_densities_away_from_edges():
    fov = 128.0
    sl = phantoms.shepp_logan_3d(fov_mm=fov)
    # the central slab at 0.5 mm: it cuts the skull, the brain, both ventricles and ellipsoid 5
    grid = VolumeGrid((6, 256, 256), 0.5)
    vol = sl.voxelize(grid, supersample=3, device="cpu")
    # independent evaluation straight from the published table, with scipy's rotations
    table = phantoms.SHEPP_LOGAN_3D_TABLE
    dens = np.asarray(phantoms.MODIFIED_SHEPP_LOGAN_DENSITIES)
    xs, ys, zs = grid.axes_mm()
    pts = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).transpose(2, 1, 0, 3)  # (z, y, x, 3)
    half = fov / 2
    radial = []
    for row in table:
        R = Rotation.from_euler("ZXZ", np.deg2rad(row[6:9])).as_matrix()
        local = (pts - row[3:6] * half) @ R / (row[0:3] * half)
        radial.append(np.linalg.norm(local, axis=-1))
    radial = np.array(radial)
    # "away from edges": the voxel's half-diagonal, in each ellipsoid's local units, keeps it
    # on one side of every boundary
    half_diag = 0.5 * np.sqrt(3) * grid.voxel_size_mm[0]
    slack = half_diag / (table[:, 0:3].min(axis=1) * half)
    clear = np.all(np.abs(radial - 1.0) > slack[:, None, None, None], axis=0)
    defined = np.tensordot(dens, (radial <= 1.0).astype(float), axes=1)
    expected_levels = (1.0, 0.2, 0.0, 0.0, 0.3)  # skull, brain, ventricles, ellipsoid 5
    for k, level in enumerate(expected_levels):
        region = clear & (radial[k] < 1.0) & np.all(radial[k + 1 :] > 1.0, axis=0)
        assert region.sum() > 20, k
        np.testing.assert_allclose(vol[region].mean(), level, rtol=0.01, atol=0.002)
        np.testing.assert_allclose(vol[region], defined[region], atol=1e-6)
    # edge voxels are partial volumes: between the lowest and highest defined values
    assert np.all(vol >= defined.min() - 1e-6) and np.all(vol <= defined.max() + 1e-6)
    assert np.any((vol > 0.21) & (vol < 0.99))


def test_shepp_logan_parameters_and_options():
    sl = phantoms.shepp_logan_3d(fov_mm=200.0)
    assert len(sl) == 10
    np.testing.assert_allclose(sl[0].semi_axes_mm, (69.0, 92.0, 81.0))
    np.testing.assert_allclose([e.density for e in sl], phantoms.MODIFIED_SHEPP_LOGAN_DENSITIES)
    orig = phantoms.shepp_logan_3d(fov_mm=200.0, modified=False)
    np.testing.assert_allclose([e.density for e in orig], phantoms.SHEPP_LOGAN_DENSITIES)
    # anisotropic field of view: the rotated ventricles stay ellipsoids with the stretched shape
    aniso = phantoms.shepp_logan_3d(fov_mm=(100.0, 200.0, 150.0))
    iso = phantoms.shepp_logan_3d(fov_mm=2.0)
    pts = np.random.default_rng(0).uniform(-1, 1, size=(20000, 3))
    stretched = pts * np.array([50.0, 100.0, 75.0])
    np.testing.assert_array_equal(aniso[2].contains(stretched), iso[2].contains(pts))
    with pytest.raises(ValueError, match="fov_mm"):
        phantoms.shepp_logan_3d(fov_mm=-1)


def test_overlapping_densities_add_and_supersampling_gives_partial_volume():
    grid = VolumeGrid((1, 1, 2), 1.0, origin_mm=(-0.5, 0.0, 0.0))  # voxels [-1, 0] and [0, 1] in x
    # a huge ball is a half-space x <= -0.5 over this tiny grid: its boundary halves the left
    # voxel; 4 samples per axis put exactly half of them inside
    half_space = phantoms.ball(1e4, 2.0, (-1e4 - 0.5, 0.0, 0.0))
    both = half_space + phantoms.ball(5.0, 0.5)  # a small ball covering both voxels adds 0.5
    np.testing.assert_allclose(both.voxelize(grid, supersample=4, device="cpu")[0, 0], [1.5, 0.5], atol=1e-4)
    # 3 samples per axis: 1 of 3 columns inside (the middle one sits on the boundary: inside)
    np.testing.assert_allclose(half_space.voxelize(grid, supersample=3, device="cpu")[0, 0], [2 * 2 / 3, 0.0], atol=1e-4)
    # densities add on the numpy path as well
    np.testing.assert_allclose(both.density_at([[-0.8, 0, 0], [0.2, 0, 0], [7, 0, 0]]), [2.5, 0.5, 0.0])


@pytest.mark.skipif(not cuda_available(), reason="no CUDA GPU: the CPU path is tested above")
def test_cuda_voxelisation_and_projection_match_cpu():
    sl = phantoms.shepp_logan_3d(fov_mm=100.0) + phantoms.cylinder(10.0, 30.0, 0.3, (5.0, 0.0, 0.0), (1.0, 1.0, 0.0))
    grid = VolumeGrid((24, 40, 36), 2.5)
    np.testing.assert_allclose(sl.voxelize(grid, device="cuda"), sl.voxelize(grid, device="cpu"), atol=1e-5)
    geometry = _random_geometry(np.random.default_rng(4), n_views=5, shape=(11, 13), pitch=(6.0, 6.0))
    cpu = sl.line_integrals(geometry, device="cpu")
    np.testing.assert_allclose(sl.line_integrals(geometry, device="cuda"), cpu, atol=1e-4 * np.abs(cpu).max())


def test_phantom_input_errors():
    with pytest.raises(ValueError, match="semi_axes_mm"):
        Ellipsoid((0, 0, 0), (1, -2, 3))
    with pytest.raises(ValueError, match="rotation"):
        Ellipsoid((0, 0, 0), (1, 2, 3), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="primitives"):
        EllipsoidPhantom([])
    with pytest.raises(ValueError, match="supersample"):
        phantoms.ball(1.0).voxelize(VolumeGrid(4), supersample=0)
    with pytest.raises(ValueError, match="radius_mm"):
        phantoms.cylinder(0.0, 1.0)
    with pytest.raises(ValueError, match="geometry"):
        phantoms.ball(1.0).line_integrals("not a geometry", device="cpu")
    with pytest.raises(ValueError, match="device"):
        phantoms.ball(1.0).voxelize(VolumeGrid(4), device="tpu")
    with pytest.raises(AttributeError):
        phantoms.ball(1.0)._primitives = ()


# ---------------------------------------------------------------------------------------------
# sine phantom and MTF
# ---------------------------------------------------------------------------------------------

FREQS = (0.13, 0.25, 0.5, 0.7, 1.0)


@pytest.fixture(scope="module")
def sine():
    return phantoms.sine_phantom(frequencies_lp_per_mm=FREQS, bar_height_mm=6.0, bar_depth_mm=6.0, padding_mm=2.0)


def test_sine_phantom_layout(sine):
    volume, grid, layout = sine
    assert grid.voxel_size_mm == (0.25, 0.25, 0.25) and volume.shape == grid.shape
    assert layout.frequencies_lp_per_mm == FREQS
    row = volume[layout.z_index, layout.y_index]
    # flat regions read their levels; each frequency region has its own x-range on the row
    np.testing.assert_allclose(row[slice(*layout.white_range)], 1.0, atol=1e-6)
    np.testing.assert_allclose(row[slice(*layout.black_range)], 0.0, atol=1e-6)
    edges = [layout.white_range, layout.black_range, *layout.regions]
    assert all(a[1] <= b[0] for a, b in zip(edges, edges[1:]))
    for f, (a, b) in zip(FREQS, layout.regions):
        seg = row[a:b]
        # the measured part holds the requested number of periods: count the peaks
        assert (b - a) * 0.25 >= 3 / f - 0.25
        spectrum = np.abs(np.fft.rfft(seg - seg.mean(), n=4096))
        peak = np.fft.rfftfreq(4096, d=0.25)[np.argmax(spectrum)]
        assert abs(peak - f) < 0.35 * f
    # the centre row lies well inside the bar
    assert volume[layout.z_index, :, slice(*layout.white_range)].mean(axis=1)[layout.y_index] == pytest.approx(1.0)


def test_sine_phantom_voxels_are_exact_means(sine):
    # means of sub-voxel means are voxel means: a 2x finer aligned grid, block-averaged
    grid = sine.grid
    d = grid.voxel_size_mm[0]
    fine = VolumeGrid(tuple(2 * n for n in grid.shape), d / 2, origin_mm=tuple(np.asarray(grid.origin_mm) - d / 4))
    fine_vol = sine.voxelize(fine).astype(np.float64)
    nz, ny, nx = grid.shape
    blocks = fine_vol.reshape(nz, 2, ny, 2, nx, 2).mean(axis=(1, 3, 5))
    np.testing.assert_allclose(blocks, sine.volume, atol=2e-6)
    # and the raw eq. 5.1 of the voxel model is sinc(pi f d) where peaks sit on voxel centres
    raw = metrics.mtf(sine.volume, sine.layout).raw
    for f, value in zip(FREQS, raw):
        if abs((1 / f / d) % 2) < 1e-9:  # even number of voxels per period: both extremes sampled
            assert value == pytest.approx(np.sinc(f * d), abs=1e-6)


def test_mtf_of_phantom_against_itself_is_one(sine):
    result = metrics.mtf(sine.volume, sine.layout, reference=sine.volume)
    np.testing.assert_allclose(result.mtf, 1.0, atol=1e-12)
    freqs, values = result
    assert tuple(freqs) == FREQS


def test_mtf_of_gaussian_blur_and_monotone_in_blur(sine):
    d = sine.grid.voxel_size_mm[0]
    f = np.asarray(FREQS)
    previous = None
    for sigma_mm in (0.2, 0.3, 0.45):
        blurred = ndimage.gaussian_filter(sine.volume.astype(np.float64), sigma_mm / d)
        result = metrics.mtf(blurred, sine, reference=sine.volume)
        np.testing.assert_allclose(result.mtf, np.exp(-2 * np.pi**2 * sigma_mm**2 * f**2), atol=0.03)
        if previous is not None:
            assert np.all(result.mtf[1:] < previous[1:]) and np.all(result.mtf <= previous + 1e-9)
        previous = result.mtf


@pytest.mark.parametrize("device", DEVICES)
def test_sine_phantom_exact_line_integrals(sine, device):
    # rays at 0, 30 and 90 degrees to the bar (90: nearly perpendicular to x, the sinc case)
    geometry = circular_geometry(np.deg2rad([0.0, 30.0, 90.0]), 300.0, 500.0, (0.7, 0.9), (5, 9))
    got = sine.line_integrals(geometry, device=device)
    src, pix = _rays(geometry)
    lo, hi = sine.box_lo_mm, sine.box_hi_mm
    numeric = np.empty(got.shape)
    for v in range(3):  # loop over views and pixels of this tiny detector; vectorised along rays
        for j in range(5):
            for i in range(9):
                d = pix[v, j, i] - src[v]
                with np.errstate(divide="ignore", invalid="ignore"):
                    ta, tb = (lo - src[v]) / d, (hi - src[v]) / d
                t0 = np.nanmax(np.minimum(ta, tb))
                t1 = np.nanmin(np.maximum(ta, tb))
                if t1 <= t0:
                    numeric[v, j, i] = 0.0
                    continue
                n = 40000
                t = t0 + (np.arange(n) + 0.5) * (t1 - t0) / n
                numeric[v, j, i] = sine.density_at(src[v] + t[:, None] * d).sum() * (t1 - t0) * np.linalg.norm(d) / n
    assert got.max() > 20
    np.testing.assert_allclose(got, numeric, atol=2e-3 * got.max())


def test_sine_phantom_bad_input():
    with pytest.raises(ValueError, match="Nyquist"):
        phantoms.sine_phantom(VolumeGrid((40, 40, 600), 0.5), frequencies_lp_per_mm=(0.5, 1.2))
    with pytest.raises(ValueError, match="Nyquist"):
        phantoms.sine_phantom(frequencies_lp_per_mm=(2.5,))
    with pytest.raises(ValueError, match="grid"):
        phantoms.sine_phantom(VolumeGrid((40, 40, 100), 0.25))
    with pytest.raises(ValueError, match="frequencies_lp_per_mm"):
        phantoms.sine_phantom(frequencies_lp_per_mm=())


def test_mtf_bad_input(sine):
    with pytest.raises(ValueError, match="shape"):
        metrics.mtf(sine.volume[:-1], sine.layout)
    with pytest.raises(ValueError, match="DC"):
        metrics.mtf(np.zeros_like(sine.volume), sine.layout)
    with pytest.raises(ValueError, match="layout"):
        metrics.mtf(sine.volume, object())


# ---------------------------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------------------------


def test_error_metrics_hand_computed():
    f = np.array([[[1.0, 2.0], [3.0, 4.0]], [[0.0, 1.0], [2.0, 2.0]]])
    f0 = np.array([[[1.0, 2.0], [3.0, 5.0]], [[0.0, 3.0], [2.0, 2.0]]])
    # sum of squares 1 + 4 = 5 over IJK = 8 voxels
    assert metrics.rms_error_eq53(f, f0) == pytest.approx(np.sqrt(5) / 8)
    assert metrics.rms_error(f, f0) == pytest.approx(np.sqrt(5 / 8))
    # ||f0||^2 = 1 + 4 + 9 + 25 + 0 + 9 + 4 + 4 = 56
    assert metrics.relative_error_percent(f, f0) == pytest.approx(100 * np.sqrt(5 / 56))
    mask = np.zeros(f.shape, bool)
    mask[0] = True  # first slice: one error of 1 among 4 voxels; ||f0||^2 = 39
    assert metrics.rms_error_eq53(f, f0, mask) == pytest.approx(1 / 4)
    assert metrics.rms_error(f, f0, mask) == pytest.approx(0.5)
    assert metrics.relative_error_percent(f, f0, mask) == pytest.approx(100 / np.sqrt(39))
    assert metrics.rms_error_eq53(f0, f0) == 0 and metrics.relative_error_percent(f0, f0) == 0


def test_correlation_properties():
    x = np.array([1.0, 2.0, 3.0])
    y = np.array([1.0, 3.0, 2.0])
    assert metrics.correlation(x[None], y[None]) == pytest.approx(0.5)  # hand-computed: 1 / sqrt(2 * 2)
    rng = np.random.default_rng(3)
    f = rng.normal(size=(5, 6, 7))
    f0 = f + 0.5 * rng.normal(size=f.shape)
    assert metrics.correlation(f, f) == pytest.approx(1.0)
    assert metrics.correlation(f, -f) == pytest.approx(-1.0)
    r = metrics.correlation(f, f0)
    assert r == pytest.approx(np.corrcoef(f[2].ravel(), f0[2].ravel())[0, 1])  # centre slice nz // 2
    assert metrics.correlation(3.5 * f - 7.0, f0) == pytest.approx(r)
    assert metrics.correlation(f, 0.2 * f0 + 100.0) == pytest.approx(r)
    assert metrics.correlation(f, f0, axis_slice=-1) == pytest.approx(np.corrcoef(f[4].ravel(), f0[4].ravel())[0, 1])
    assert metrics.correlation(f, f0, axis_slice="all") == pytest.approx(np.corrcoef(f.ravel(), f0.ravel())[0, 1])
    mask = rng.random(f.shape) < 0.5
    want = np.corrcoef(f[2][mask[2]], f0[2][mask[2]])[0, 1]
    assert metrics.correlation(f, f0, mask=mask) == pytest.approx(want)
    assert metrics.correlation(f, f0, mask=mask[2]) == pytest.approx(want)


def test_metric_bad_input():
    a = np.ones((3, 4, 5))
    with pytest.raises(ValueError, match="mask: selects no voxels"):
        metrics.rms_error(a, a, np.zeros(a.shape, bool))
    with pytest.raises(ValueError, match="f0: expected shape"):
        metrics.rms_error_eq53(a, a[:, :, :4])
    with pytest.raises(ValueError, match="mask: expected shape"):
        metrics.relative_error_percent(a, a, np.ones((3, 4), bool))
    with pytest.raises(ValueError, match="constant"):
        metrics.correlation(a, a)
    with pytest.raises(ValueError, match="axis_slice"):
        metrics.correlation(a, a, axis_slice=3)
    with pytest.raises(ValueError, match="f0: is zero"):
        metrics.relative_error_percent(a, 0 * a)
    with pytest.raises(ValueError, match="non-finite"):
        metrics.rms_error(a * np.nan, a)


def test_metrics_reject_what_they_would_silently_misread():
    """Complex images lost their imaginary part (a ComplexWarning), masked arrays their mask,
    a constant image gave r = 4e-16 instead of an error, 1-D/4-D images skipped the centre
    slice, huge values overflowed to inf, fractional x_range was truncated, margin_px=None
    raised a TypeError."""
    rng = np.random.default_rng(8)
    f, f0 = rng.random((4, 5, 6)), rng.random((4, 5, 6))
    with pytest.raises(ValueError, match=r"^f: expected a real-valued numeric array, got dtype complex128$"):
        metrics.rms_error(f + 1j, f0)
    with pytest.raises(ValueError, match=r"^volume: expected a real-valued numeric array, got dtype complex128$"):
        metrics.line_profile(f + 0j)
    with pytest.raises(ValueError, match=r"^f0: is a masked array with masked values; pass its data and mask="):
        metrics.relative_error_percent(f, np.ma.masked_array(f0, mask=f0 > 0.5))
    assert metrics.rms_error(f, np.ma.masked_array(f0)) == metrics.rms_error(f, f0)  # nothing masked: plain data
    for c in (0.1, 1 / 3, 123.456):  # mean(x) != x in floating point for these
        with pytest.raises(ValueError, match=r"^f: is constant over the selected voxels"):
            metrics.correlation(np.full(f.shape, c), f0)
    for shape in ((120,), (1, 4, 5, 6)):
        with pytest.raises(ValueError, match=r"^f: expected a volume \(nz, ny, nx\) or a slice \(ny, nx\)"):
            metrics.correlation(f.reshape(shape), f0.reshape(shape))
    with pytest.raises(ValueError, match=r"^mask: expected shape \(4, 5, 6\) like f or \(5, 6\) like its slice 2, got \(1, 5, 6\)$"):
        metrics.correlation(f, f0, mask=np.ones((1, 5, 6), bool))
    only_slice_0 = np.zeros(f.shape, bool)
    only_slice_0[0] = True
    with pytest.raises(ValueError, match=r"^mask: selects no voxels in slice 2$"):
        metrics.correlation(f, f0, mask=only_slice_0)
    # huge values: exact answers instead of inf (d = 1e200 everywhere; r of x and 2x + c is 1)
    big = np.full((2, 3), 3e200)
    assert metrics.rms_error(big, big - 1e200) == pytest.approx(1e200, rel=1e-12)
    assert metrics.rms_error_eq53(big, big - 1e200) == pytest.approx(1e200 * np.sqrt(6) / 6, rel=1e-12)
    assert metrics.relative_error_percent(big - 1e200, big) == pytest.approx(100 / 3, rel=1e-12)
    assert metrics.correlation(1e200 * f, 2e200 * f + 5.0) == pytest.approx(1.0, abs=1e-12)
    v = np.arange(24, dtype=np.float32).reshape(4, 6)
    for bad in ((0.5, 3.7), "03", (True, 3)):
        with pytest.raises(ValueError, match=r"^x_range: expected \(start, stop\) integer column indices"):
            metrics.line_profile(v, x_range=bad)
    np.testing.assert_array_equal(metrics.line_profile(v, x_range=(np.int64(1), 3)), [13.0, 14.0])
    geometry = circular_geometry(np.linspace(0, 2 * np.pi, 8, endpoint=False), 100.0, 150.0, 1.5, (8, 10))
    for bad in (None, "1", True):
        with pytest.raises(ValueError, match=r"^margin_px: expected a non-negative number of pixels"):
            metrics.fov_mask(VolumeGrid(8), geometry, margin_px=bad)


def test_line_profile():
    v = np.arange(4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6)
    np.testing.assert_array_equal(metrics.line_profile(v), v[2, 2])
    np.testing.assert_array_equal(metrics.line_profile(v, z=1, y=4, x_range=(1, 5)), v[1, 4, 1:5])
    np.testing.assert_array_equal(metrics.line_profile(v[0], y=0), v[0, 0])
    with pytest.raises(ValueError, match="x_range"):
        metrics.line_profile(v, x_range=(4, 2))
    with pytest.raises(ValueError, match="y"):
        metrics.line_profile(v, y=5)


def test_fov_mask_circular_scan_is_the_reconstructable_cylinder():
    sid, sdd, du, nu = 647.7, 1168.4, 0.388 * 8, 127  # the reference scan, coarser pixels
    geometry = circular_geometry(np.linspace(0, 2 * np.pi, 180, endpoint=False), sid, sdd, (du, 0.776 * 8), (47, nu))
    grid = VolumeGrid((9, 120, 120), 2.0)
    mask = metrics.fov_mask(grid, geometry)
    half_fan = np.arctan(nu * du / 2 / sdd)
    radius = sid * np.sin(half_fan)  # the circle every ray fan covers, at z = 0
    xs, ys, _ = grid.axes_mm()
    rho = np.hypot(xs[None, :], ys[:, None])
    centre = mask[4]
    assert np.all(centre[rho < radius - 2.0]) and not np.any(centre[rho > radius + 0.5])


def test_fov_mask_matches_brute_force_projection():
    geometry = _random_geometry(np.random.default_rng(11), n_views=5, shape=(20, 30), pitch=(3.0, 3.0))
    grid = VolumeGrid((20, 22, 24), 4.0)
    mask = metrics.fov_mask(grid, geometry, margin_px=1.5)
    xs, ys, zs = grid.axes_mm()
    pts = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).transpose(2, 1, 0, 3).reshape(-1, 3)
    seen = np.ones(len(pts), bool)
    src, pix = _rays(geometry)
    for k in range(geometry.n_views):  # ray-cast each voxel centre onto the detector plane
        normal = geometry.normal[k]
        d = pts - src[k]
        depth = d @ normal
        t = (geometry.detector[k] - src[k]) @ normal / depth
        hit = src[k] + t[:, None] * d - geometry.detector[k]
        B = np.stack([geometry.u[k], geometry.v[k]], axis=1)
        ij = np.linalg.lstsq(B, hit.T, rcond=None)[0].T + (np.array([30, 20]) - 1) / 2
        seen &= (depth > 0) & np.all((ij >= -0.5 + 1.5) & (ij <= np.array([30, 20]) - 0.5 - 1.5), axis=1)
    assert 0 < seen.sum() < seen.size
    np.testing.assert_array_equal(mask.ravel(), seen)


# ---------------------------------------------------------------------------------------------
# projection noise (cbct.noise)
# ---------------------------------------------------------------------------------------------


def _exact_log_moments(p, i0, sigma, min_counts=1.0):
    """Mean and variance of -log(max(N + sigma Z, min_counts) / i0), N ~ Poisson(i0 e^-p),
    Z ~ N(0, 1): sums over scipy's Poisson pmf (+-20 sd) and Gauss-Hermite nodes for Z."""
    lam = i0 * np.exp(-p)
    n = np.arange(max(0, int(lam - 20 * np.sqrt(lam))), int(lam + 20 * np.sqrt(lam)) + 1)
    w = stats.poisson.pmf(n, lam)
    if sigma:
        z, gw = np.polynomial.hermite_e.hermegauss(80)
        c, w = n[:, None] + sigma * z[None, :], w[:, None] * (gw / gw.sum())[None, :]
    else:
        c = n.astype(np.float64)
    assert abs(w.sum() - 1) < 1e-9
    f = -np.log(np.maximum(c, min_counts) / i0)
    mean = (w * f).sum()
    return mean, (w * (f - mean) ** 2).sum()


@pytest.mark.parametrize("p, sigma", [(1.0, 0.0), (1.0, 30.0), (2.5, 0.0)])
def test_transmission_noise_moments_match_the_poisson_log_model(p, sigma):
    i0 = 1e4
    y = cbct.transmission_noise(np.full((8, 250, 500), p, np.float32), i0, seed=7, electronic_sigma=sigma)
    assert y.shape == (8, 250, 500) and y.dtype == np.float32
    y = y.astype(np.float64)
    mean, var = _exact_log_moments(p, i0, sigma)
    se = np.sqrt(var / y.size)
    assert abs(y.mean() - mean) < 4 * se
    # the -log bias, ~ Var/2 = (lam + sigma^2) / (2 lam^2), is resolved: 8-19 standard errors
    lam = i0 * np.exp(-p)
    assert y.mean() - p > 6 * se and abs((mean - p) / ((lam + sigma**2) / (2 * lam**2)) - 1) < 0.02
    sd_var = np.sqrt(2 / (y.size - 1))  # relative sd of a sample variance (near-Gaussian samples)
    assert abs(y.var() / var - 1) < 4 * sd_var
    ev = cbct.expected_variance(np.full((1, 1, 1), p, np.float32), i0, electronic_sigma=sigma)
    assert ev.shape == (1, 1, 1) and abs(ev.item() / var - 1) < 6 / lam  # delta method: O(1/lam)
    assert abs(y.var() / ev.item() - 1) < 4 * sd_var + 6 / lam


def test_transmission_noise_per_view_i0_and_expected_variance_by_hand():
    i0 = np.array([2e3, 5e3, 2e4, 1e5]).reshape(4, 1, 1)  # a per-view tube output
    p = np.full((4, 200, 300), 0.5, np.float32)
    y = cbct.transmission_noise(p, i0, seed=3).astype(np.float64)
    want = cbct.expected_variance(p, i0)
    np.testing.assert_allclose(want[:, 0, 0], np.exp(0.5) / i0.ravel(), rtol=1e-6)
    got = y.reshape(4, -1).var(axis=1)
    np.testing.assert_allclose(got, want[:, 0, 0], rtol=4 * np.sqrt(2 / 6e4) + 6 * np.exp(0.5) / 2e3)
    # hand-computed: (100 + 10^2) / 100^2 at p = 0; a flat field broadcasts over views
    np.testing.assert_allclose(cbct.expected_variance(np.zeros((2, 1, 3)), np.full((1, 3), 100.0), 10.0), 0.02)
    # far beyond the dynamic range: infinite, not NaN
    assert np.isposinf(cbct.expected_variance(np.array([1e4]), 1e4)).all()
    assert np.isposinf(cbct.expected_variance(np.array([1e4]), 1e4, electronic_sigma=2.0)).all()


def test_transmission_noise_is_reproducible_and_independent_of_chunking():
    rng = np.random.default_rng(0)
    p = rng.uniform(0.0, 4.0, size=(9, 6, 7)).astype(np.float32)
    whole = cbct.transmission_noise(p, 500.0, seed=11, electronic_sigma=3.0)
    assert np.array_equal(whole, cbct.transmission_noise(p, 500.0, seed=11, electronic_sigma=3.0))
    assert not np.array_equal(whole, cbct.transmission_noise(p, 500.0, seed=12, electronic_sigma=3.0))
    assert not np.array_equal(cbct.transmission_noise(p, 500.0, seed=None), cbct.transmission_noise(p, 500.0, seed=None))
    for cuts in ([1], [3, 4], [2, 5, 8], list(range(1, 9))):
        edges = [0, *cuts, 9]
        chunks = [cbct.transmission_noise(p[a:b], 500.0, seed=11, electronic_sigma=3.0, first_view=a)
                  for a, b in zip(edges[:-1], edges[1:])]
        assert np.array_equal(np.concatenate(chunks), whole), cuts
    # a view's noise depends only on the seed, its index and its own values
    q = p.copy()
    q[0] += 1.0
    assert np.array_equal(cbct.transmission_noise(q, 500.0, seed=11, electronic_sigma=3.0)[1:], whole[1:])
    # the documented scheme: view k draws Poisson, then Gaussian, from SeedSequence(seed).spawn(n)[k]
    k = 4
    g = np.random.default_rng(np.random.SeedSequence(11).spawn(9)[k])
    lam = 500.0 * np.exp(-p[k].astype(np.float64))
    counts = g.poisson(lam) + g.normal(0.0, 3.0, size=lam.shape)
    np.testing.assert_array_equal(whole[k], (-np.log(np.maximum(counts, 1.0) / 500.0)).astype(np.float32))


def test_transmission_noise_memory_is_a_few_views():
    import tracemalloc

    from cbct.noise import NOISE_BYTES_PER_PIXEL

    p = np.ones((24, 100, 150), np.float32)
    tracemalloc.start()
    try:
        y = cbct.transmission_noise(p, 1e4, seed=0, electronic_sigma=2.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak - y.nbytes < NOISE_BYTES_PER_PIXEL * 100 * 150 + (64 << 10)  # vs 8 B/pixel for the whole stack in float64
    assert 8 * p.size > NOISE_BYTES_PER_PIXEL * 100 * 150 + (64 << 10)


def test_photon_starvation_gives_finite_values_at_the_clamp():
    p = np.full((4, 50, 50), 30.0, np.float32)  # 10 e^-30 ~ 1e-12 photons expected: none arrive
    y = cbct.transmission_noise(p, 10.0, seed=1)
    assert np.all(y == np.float32(np.log(10.0)))
    y = cbct.transmission_noise(p, 10.0, seed=1, min_counts=0.25)
    assert np.all(y == np.float32(np.log(40.0)))
    # electronic noise alone: counts = 2 Z, clamped below 1 count, i.e. with probability Phi(0.5)
    y = cbct.transmission_noise(p, 10.0, seed=1, electronic_sigma=2.0)
    assert np.all(np.isfinite(y)) and y.max() == np.float32(np.log(10.0))
    at_clamp = np.mean(y == np.float32(np.log(10.0)))
    q = stats.norm.cdf(0.5)
    assert abs(at_clamp - q) < 4 * np.sqrt(q * (1 - q) / y.size)
    assert np.all(y[y < np.float32(np.log(10.0))] >= -np.log(2.0 * 8.0 / 10.0))  # no 8-sigma Gaussian draws


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"line_integrals": np.zeros((3, 4))}, r"^line_integrals: expected a 3-D array \(n_views, nv, nu\), got shape \(3, 4\)$"),
        ({"line_integrals": np.zeros((2, 3, 4), complex)}, r"^line_integrals: expected a real-valued array .*complex128$"),
        ({"line_integrals": np.zeros((2, 3, 4), bool)}, r"^line_integrals: expected a real-valued array .*bool$"),
        ({"line_integrals": "p.raw"}, r"^line_integrals: expected a real-valued array"),
        ({"line_integrals": np.where(np.arange(24).reshape(2, 3, 4) == 17, np.nan, 0.0)},
         r"^line_integrals: view 1 contains non-finite values \(NaN or Inf\)$"),
        ({"i0": 0.0}, r"^i0: expected finite photon counts > 0 per pixel, got 0.0$"),
        ({"i0": -5}, r"^i0: expected finite photon counts > 0"),
        ({"i0": np.inf}, r"^i0: expected finite photon counts > 0"),
        ({"i0": np.array([1.0, 2.0, 0.0, 4.0])}, r"^i0: expected finite photon counts > 0 per pixel, got 0.0$"),
        ({"i0": np.ones(3)}, r"^i0: shape \(3,\) does not broadcast to the line integrals' \(2, 3, 4\)"),
        ({"i0": np.ones(0)}, r"^i0: is empty"),
        ({"i0": True}, r"^i0: expected photons per pixel"),
        ({"i0": "1e4"}, r"^i0: expected a real-valued array"),
        ({"i0": 1e30}, r"^i0: the expected counts i0 \* exp\(-line_integrals\) of view 0 reach 1e\+30, beyond the 1e\+18"),
        ({"seed": -1}, r"^seed: expected an integer >= 0 or None, got -1$"),
        ({"seed": 1.5}, r"^seed: expected an integer >= 0 or None, got 1.5$"),
        ({"seed": "3"}, r"^seed: expected an integer >= 0 or None"),
        ({"seed": True}, r"^seed: expected an integer >= 0 or None"),
        ({"electronic_sigma": -1.0}, r"^electronic_sigma: expected a finite number >= 0, got -1.0$"),
        ({"electronic_sigma": np.nan}, r"^electronic_sigma: expected a finite number >= 0"),
        ({"electronic_sigma": "5"}, r"^electronic_sigma: expected a real number"),
        ({"electronic_sigma": True}, r"^electronic_sigma: expected a real number"),
        ({"min_counts": 0.0}, r"^min_counts: expected a finite number > 0, got 0.0$"),
        ({"min_counts": np.inf}, r"^min_counts: expected a finite number > 0"),
        ({"first_view": -2}, r"^first_view: expected an integer >= 0"),
        ({"first_view": 1.0}, r"^first_view: expected an integer >= 0"),
    ],
)
def test_transmission_noise_bad_input(kwargs, message):
    args = {"line_integrals": np.zeros((2, 3, 4), np.float32), "i0": 1e4, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=message) as info:
        cbct.transmission_noise(args.pop("line_integrals"), args.pop("i0"), **args)
    assert "\n" not in str(info.value)


def test_expected_variance_bad_input():
    with pytest.raises(ValueError, match=r"^line_integrals: contains non-finite values"):
        cbct.expected_variance(np.array([0.0, np.inf]), 1e4)
    with pytest.raises(ValueError, match=r"^i0: expected finite photon counts > 0"):
        cbct.expected_variance(np.zeros((2, 3, 4)), -1.0)
    with pytest.raises(ValueError, match=r"^electronic_sigma: expected a finite number >= 0"):
        cbct.expected_variance(np.zeros((2, 3, 4)), 1e4, electronic_sigma=-0.5)
    with pytest.raises(ValueError, match=r"^line_integrals: expected a real-valued array"):
        cbct.expected_variance(np.zeros(3, complex), 1e4)


def _noise_scan(folder, n_views=12, nv=48, nu=64, size=16):
    return write_circular_scan(folder, n_views=n_views, nv=nv, nu=nu, size=size, pitch_mm=0.6)


def test_project_noise_option_adds_the_expected_variance(tmp_path, capsys):
    from cbct import io
    from cbct.cli import main

    cfg = _noise_scan(tmp_path)
    ball = ["project", str(cfg), "--phantom", "ball", "--density", "0.15", "-q"]
    assert main([*ball, "-o", str(tmp_path / "clean.h5")]) == 0
    noisy = [*ball, "--noise-i0", "1e4", "--electronic-sigma", "30", "--noise-seed", "5"]
    assert main([*noisy, "-o", str(tmp_path / "noisy.h5")]) == 0
    clean, _ = io.read_projections(tmp_path / "clean.h5")
    y, _ = io.read_projections(tmp_path / "noisy.h5")
    assert clean.max() > 1.2 and clean.min() == 0  # the ball, and unattenuated rays beside it
    # the difference, standardised by the delta-method variance, has unit variance (electronic
    # noise is 9-45 % of it, so a dropped --electronic-sigma fails) and the -log bias as mean
    ev = cbct.expected_variance(clean, 1e4, electronic_sigma=30.0)
    z = (y.astype(np.float64) - clean) / np.sqrt(ev)
    n = z.size
    assert abs(z.var() - 1) < 4 * np.sqrt(2 / n) + 0.005
    assert abs(z.mean() - np.mean(np.sqrt(ev) / 2)) < 4 / np.sqrt(n)
    # exactly the library's noise, and recorded in the metadata
    np.testing.assert_array_equal(y, cbct.transmission_noise(clean, 1e4, seed=5, electronic_sigma=30.0))
    prov = io.provenance_h5(tmp_path / "noisy.h5")
    assert (prov["noise_i0"], prov["noise_seed"], prov["seed"], prov["noise_electronic_sigma"], prov["noise_min_counts"]) \
        == (1e4, 5, 5, 30.0, 1.0)
    assert "Poisson" in prov["noise"] and "noise_i0" not in io.provenance_h5(tmp_path / "clean.h5")
    # views in small chunks (--memory) give the same bytes; the default seed is 0, recorded
    assert main([*ball, "--noise-i0", "1e4", "-o", str(tmp_path / "a.raw")]) == 0
    assert main([*ball, "--noise-i0", "1e4", "-o", str(tmp_path / "b.raw"), "--memory", "420kB"]) == 0
    assert (tmp_path / "a.raw").read_bytes() == (tmp_path / "b.raw").read_bytes()
    side = json.loads((tmp_path / "a.raw.json").read_text())["provenance"]
    assert side["noise_seed"] == 0 and side["seed"] == 0 and side["noise_electronic_sigma"] == 0.0


def test_project_noise_option_on_the_streaming_volume_path(tmp_path, capsys):
    from cbct import io
    from cbct.cli import main

    cfg = _noise_scan(tmp_path, nv=24, nu=32, size=32)
    io.write_volume(tmp_path / "vol.h5", 0.05 * np.random.default_rng(2).random((32, 32, 32), dtype=np.float32),
                    VolumeGrid(32, 1.0))
    base = ["project", str(cfg), str(tmp_path / "vol.h5"), "-q"]
    assert main([*base, "-o", str(tmp_path / "clean.h5")]) == 0
    assert main([*base, "--noise-i0", "300", "--noise-seed", "9", "-o", str(tmp_path / "a.h5")]) == 0
    assert main([*base[:-1], "--noise-i0", "300", "--noise-seed", "9", "-o", str(tmp_path / "b.h5"), "--memory", "330kB"]) == 0
    assert "the volume does not fit" in capsys.readouterr().err
    clean, _ = io.read_projections(tmp_path / "clean.h5")
    a, _ = io.read_projections(tmp_path / "a.h5")
    b, _ = io.read_projections(tmp_path / "b.h5")
    assert np.array_equal(a, b) and not np.array_equal(a, clean)
    np.testing.assert_array_equal(a, cbct.transmission_noise(clean, 300.0, seed=9))


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--electronic-sigma", "3"], "--electronic-sigma: only used with --noise-i0"),
        (["--noise-seed", "3"], "--noise-seed: only used with --noise-i0"),
        (["--noise-i0", "0"], "--noise-i0: expected a finite number > 0, got 0.0"),
        (["--noise-i0", "nan"], "--noise-i0: expected a finite number > 0, got nan"),
        (["--noise-i0", "1e20"], "--noise-i0: expected at most 1e18 photons per pixel"),
        (["--noise-i0", "1e4", "--noise-seed", "-1"], "--noise-seed: expected an integer >= 0, got -1"),
        (["--noise-i0", "1e4", "--electronic-sigma", "-2"], "--electronic-sigma: expected a finite number >= 0"),
        (["--noise-i0", "1e4", "--memory", "100kB"], "--memory: 97.7 KiB is too small: the noise of one view needs"),
    ],
)
def test_project_noise_option_bad_input(tmp_path, capsys, extra, message):
    from cbct.cli import main

    cfg = _noise_scan(tmp_path)
    (tmp_path / "p.raw").write_bytes(b"previous")
    assert main(["project", str(cfg), "--phantom", "ball", "-o", str(tmp_path / "p.raw"), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("cbct project: error: ") and message in err, err
    assert (tmp_path / "p.raw").read_bytes() == b"previous"


def test_head_phantom_line_integrals_match_quadrature():
    """The life-size head's exact line integrals (ellipsoid and cylinder chords) against
    numerical quadrature of its density along the same rays, including rays through the fine
    resolution insert."""
    from cbct.geometry import circular_geometry
    from phantoms import head_phantom_3d

    head = head_phantom_3d()
    g = circular_geometry([0.0, 1.1], 647.7, 1168.4, (24.0, 9.0), (5, 9))  # 9 x 5 rays per view across the head
    exact = head.line_integrals(g, device="cpu")
    n = 10001  # samples along each ray, 0.05 mm apart
    t = (np.arange(n) + 0.5) / n
    for view in range(g.n_views):
        s = g.source[view]
        jj, ii = np.meshgrid(np.arange(5) - 2.0, np.arange(9) - 4.0, indexing="ij")
        pixels = g.detector[view] + ii[..., None] * g.u[view] + jj[..., None] * g.v[view]  # (5, 9, 3)
        length = np.linalg.norm(pixels - s, axis=-1)
        # the head lies between 400 and 900 mm from the source: integrate there only
        t0, t1 = 400.0 / length, 900.0 / length
        tt = t0[..., None] + (t1 - t0)[..., None] * t
        points = s + tt[..., None] * (pixels - s)[..., None, :]
        quad = head.density_at(points).mean(axis=-1) * (t1 - t0) * length
        np.testing.assert_allclose(exact[view], quad, rtol=2e-3, atol=0.05)
    assert exact.max() > 150  # the rays cross the head (about 1 per mm of brain, 1.8 of bone)
    # values relative to water: the insert's 2 mm bone cylinder (x = 6.45 mm) inside ellipsoid 5
    # (1.06), just beyond the insert's end, the 3 mm low-contrast sphere in brain, the air cell
    values = head.density_at(np.array([[6.45, 20.0, 0.0], [0.0, 20.0, 16.0], [5.0, -14.0, 0.0], [8.0, 8.0, 0.0]]))
    np.testing.assert_allclose(values, [1.815, 1.06, 1.055, 0.0], atol=1e-9)
