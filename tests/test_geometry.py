"""Geometry conventions: round trips and the projection-matrix definition (cbct.geometry)."""

import numpy as np
import pytest

import cbct
from cbct.geometry import Geometry, VolumeGrid, circular_geometry, concatenate, rotation_matrix

from _helpers import random_tilted_geometry


def _random_geometry(rng, n=7, shape=(9, 13)):
    """Arbitrary poses: source ~600 mm out in a random direction, detector ~400 mm beyond, tilted
    a little away from perpendicular, non-square pixels."""
    return random_tilted_geometry(rng, n, shape, source_mm=600, detector_mm=400, jitter_mm=20, pitch_mm=(0.4, 0.7))


def _project(P, points):
    h = np.einsum("ij,nj->ni", P, np.concatenate([points, np.ones((len(points), 1))], axis=1))
    return h[:, 0] / h[:, 2], h[:, 1] / h[:, 2], h[:, 2]


def test_circular_geometry_follows_spec():
    beta = np.deg2rad([0.0, 90.0, 200.0])
    g = circular_geometry(beta, 647.7, 647.7 + 520.7, (0.388, 0.776), (374, 1014))
    c, s = np.cos(beta), np.sin(beta)
    np.testing.assert_allclose(g.source, 647.7 * np.stack([c, s, 0 * c], 1), atol=1e-12)
    np.testing.assert_allclose(g.detector, -520.7 * np.stack([c, s, 0 * c], 1), atol=1e-12)
    np.testing.assert_allclose(g.u, 0.388 * np.stack([-s, c, 0 * c], 1), atol=1e-12)
    np.testing.assert_allclose(g.v, np.tile([0, 0, 0.776], (3, 1)), atol=1e-12)
    np.testing.assert_allclose(g.source_to_detector_mm, 647.7 + 520.7)
    np.testing.assert_allclose(g.source_to_isocentre_mm, 647.7)
    # w = 1 at the isocentre for a circular scan, and it projects to the detector centre
    i, j, w = _project(g.to_matrices()[1], np.zeros((1, 3)))
    np.testing.assert_allclose([i[0], j[0], w[0]], [(1014 - 1) / 2, (374 - 1) / 2, 1.0], atol=1e-9)


def test_round_trips_vectors_cone_vec_matrices():
    rng = np.random.default_rng(1)
    g = _random_geometry(rng)
    g2 = Geometry.from_cone_vec(g.to_cone_vec(), g.shape)
    assert g2 == g
    g3 = Geometry.from_matrices(g.to_matrices(), g.shape, source_to_detector_mm=g.source_to_detector_mm)
    for name in ("source", "detector", "u", "v"):
        np.testing.assert_allclose(getattr(g3, name), getattr(g, name), atol=1e-9, rtol=0)
    # matrices are defined only up to scale and sign
    P = g.to_matrices() * rng.uniform(-3, 3, size=(len(g), 1, 1))
    g4 = Geometry.from_matrices(P, g.shape, source_to_detector_mm=g.source_to_detector_mm)
    np.testing.assert_allclose(g4.to_cone_vec(), g.to_cone_vec(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(g4.to_matrices(), g.to_matrices(), atol=1e-9, rtol=1e-12)


def test_default_virtual_detector_has_the_same_projection():
    rng = np.random.default_rng(2)
    g = _random_geometry(rng)
    virtual = Geometry.from_matrices(g.to_matrices(), g.shape)
    np.testing.assert_allclose(virtual.source, g.source, atol=1e-9)
    np.testing.assert_allclose(virtual.to_matrices(), g.to_matrices(), atol=1e-9, rtol=1e-10)
    np.testing.assert_allclose(virtual.source_to_detector_mm, g.source_to_isocentre_mm, rtol=1e-12)


def test_matrix_maps_every_pixel_ray_back_onto_its_pixel():
    rng = np.random.default_rng(3)
    g = _random_geometry(rng)
    P = g.to_matrices()
    nv, nu = g.shape
    jj, ii = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
    for k in range(len(g)):
        pix = g.pixel_centres(k).reshape(-1, 3)
        for t in (0.3, 0.5, 1.0, 1.7):  # anywhere along the ray, before or beyond the detector
            points = g.source[k] + t * (pix - g.source[k])
            i, j, w = _project(P[k], points)
            np.testing.assert_allclose(i, ii.ravel(), atol=1e-9)
            np.testing.assert_allclose(j, jj.ravel(), atol=1e-9)
            # w is depth along the normal over the isocentre's depth
            depth = (points - g.source[k]) @ g.normal[k]
            np.testing.assert_allclose(w, depth / g.source_to_isocentre_mm[k], rtol=1e-10)


def test_subset_concatenate_and_rigid_transform():
    rng = np.random.default_rng(4)
    g = _random_geometry(rng, n=6)
    assert len(g[1:4]) == 3 and g[2] == g[[2]]
    assert concatenate([g[:2], g[2:]]) == g
    with pytest.raises(ValueError, match="detector shape"):
        concatenate([g, circular_geometry([0.0], 500, 900, 1.0, (3, 3))])
    R = rotation_matrix([1.0, 2.0, -0.5], np.deg2rad(30))
    t = np.array([12.0, -4.0, 7.5])
    moved = g.transformed(R, t)
    # a point moved with the scanner projects to the same pixel
    X = rng.normal(scale=50, size=(20, 3))
    for k in range(len(g)):
        a = _project(g.to_matrices()[k], X)[:2]
        b = _project(_world_matrix(moved, k), X @ R.T + t)[:2]
        np.testing.assert_allclose(b, a, atol=1e-8)
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, t
    assert np.allclose(g.transformed(H).to_cone_vec(), moved.to_cone_vec())


def _world_matrix(geometry, k):
    # Projection without the isocentre normalisation (the isocentre moved with the scanner's frame
    # only in the transformed geometry's point of view; pixel coordinates do not depend on w's scale).
    B = np.stack([geometry.u[k], geometry.v[k], geometry.detector[k] - geometry.source[k]], axis=1)
    nv, nu = geometry.shape
    C = np.array([[1.0, 0, (nu - 1) / 2], [0, 1.0, (nv - 1) / 2], [0, 0, 1.0]])
    KR = C @ np.linalg.inv(B)
    return np.concatenate([KR, -(KR @ geometry.source[k])[:, None]], axis=1)


def test_geometry_rejects_bad_input():
    good = dict(source=[[500.0, 0, 0]], detector=[[-400.0, 0, 0]], u=[[0, 1.0, 0]], v=[[0, 0, 1.0]], shape=(4, 4))
    with pytest.raises(ValueError, match="parallel"):
        Geometry(**{**good, "v": [[0, 2.0, 0]]})
    with pytest.raises(ValueError, match="detector plane"):
        Geometry(**{**good, "detector": [[500.0, 3.0, 1.0]]})
    with pytest.raises(ValueError, match="non-finite"):
        Geometry(**{**good, "source": [[np.nan, 0, 0]]})
    with pytest.raises(ValueError, match="expected 1 views"):
        Geometry(**{**good, "u": [[0, 1.0, 0], [0, 1.0, 0]]})
    with pytest.raises(ValueError, match="empty"):
        Geometry(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), (4, 4))
    with pytest.raises(ValueError, match="detector shape"):
        Geometry(**{**good, "shape": (0, 4)})
    with pytest.raises(ValueError, match="source_to_detector_mm"):
        circular_geometry([0.0], 600, 500, 1.0, (4, 4))
    with pytest.raises(ValueError, match="cone_vec"):
        Geometry.from_cone_vec(np.zeros((3, 11)), (4, 4))
    g = Geometry(**good)
    assert g.source.flags.writeable is False


def test_volume_grid_default_is_centred_and_matches_appendix_isocenter():
    grid = VolumeGrid(512, 0.5)
    assert grid.shape == (512, 512, 512)
    np.testing.assert_allclose(grid.origin_mm, (-127.75,) * 3)
    np.testing.assert_allclose(grid.centre_mm, 0.0, atol=1e-12)
    lo, hi = grid.bounds_mm
    np.testing.assert_allclose(lo, -128.0)
    np.testing.assert_allclose(hi, 128.0)
    g = VolumeGrid((4, 6, 8), (0.5, 1.0, 2.0))
    x, y, z = g.axes_mm()
    assert (len(x), len(y), len(z)) == (8, 6, 4)
    np.testing.assert_allclose([x[0], y[0], z[0]], [-1.75, -2.5, -3.0])
    np.testing.assert_allclose(g.index_to_world(g.world_to_index([[1.0, 2.0, 3.0]])), [[1.0, 2.0, 3.0]])
    s = g.slab(1, 3)
    assert s.shape == (2, 6, 8)
    np.testing.assert_allclose(s.axes_mm()[2], z[1:3])
    with pytest.raises(ValueError, match="voxel_size_mm"):
        VolumeGrid(8, -1.0)
    with pytest.raises(ValueError, match="slab"):
        g.slab(3, 3)


def test_public_api_names():
    assert cbct.Geometry is Geometry and cbct.VolumeGrid is VolumeGrid
    assert cbct.circular_geometry is circular_geometry


# -- poses (4x4) <-> geometry --------------------------------------------------------------------

def test_from_poses_inverts_to_poses_and_z_points_back_along_the_beam():
    g = circular_geometry(np.deg2rad([0.0, 75.0, 200.0]), 647.7, 647.7 + 520.7, (0.388, 0.776), (6, 10))
    S, D = g.to_poses()
    assert S.shape == D.shape == (3, 4, 4)
    np.testing.assert_allclose(D[:, :3, :3] @ np.swapaxes(D[:, :3, :3], 1, 2), np.tile(np.eye(3), (3, 1, 1)), atol=1e-12)
    # circular scan: u is the tangent, v the rotation axis and z = u x v points from the detector to the source
    beta = np.deg2rad([0.0, 75.0, 200.0])
    np.testing.assert_allclose(D[:, :3, 2], np.stack([np.cos(beta), np.sin(beta), 0 * beta], 1), atol=1e-12)
    np.testing.assert_allclose(D[:, :3, 2], -g.normal, atol=1e-12)
    h = Geometry.from_poses(S, D, g.shape, g.pixel_pitch_mm)
    assert h.shape == g.shape
    for key in ("source", "detector", "u", "v"):
        np.testing.assert_allclose(getattr(h, key), getattr(g, key), atol=1e-12)
    # one pose, scalar pitch; the source pose's rotation is ignored (a point source)
    one = Geometry.from_poses(np.eye(4), D[1], (6, 10), 0.5)
    np.testing.assert_allclose(one.u[0], 0.5 * D[1, :3, 0])
    np.testing.assert_allclose(one.v[0], 0.5 * D[1, :3, 1])
    np.testing.assert_allclose(one.source[0], 0.0)


def test_from_poses_matches_the_robots_constructions():
    """The robots' 4x4 poses (robots.views.realised_poses, robots.errors.robot_derived_poses) turn
    into the views they were solved for, as the study builds them."""
    from cbct.study.errors import robot_derived_geometry
    from robots.errors import robot_derived_poses
    from robots.views import detector_pose, realised_poses, solve_poses

    g = circular_geometry(np.deg2rad(np.linspace(-190.0, 10.0, 5)), 647.7, 647.7 + 520.7, (0.388, 0.776), (374, 1014))
    S, D = g.to_poses()
    qu, qp = solve_poses(S, D).first_pairs()
    Ts, Td = realised_poses(qu, qp)
    h = Geometry.from_poses(Ts, Td, g.shape, (0.388, 0.776))
    for key in ("source", "detector", "u", "v"):
        np.testing.assert_allclose(getattr(h, key), getattr(g, key), atol=1e-6)
    np.testing.assert_allclose(D, detector_pose(g.detector, g.u, g.v), atol=1e-12)
    # error-free robots: the poses they report are the nominal views'
    Ts, Td, _ = robot_derived_poses(g.source, g.detector, g.u, g.v, seed=0, encoder=False, dh_residual_mm=0.0,
                                    dh_residual_deg=0.0)
    e = Geometry.from_poses(Ts, Td, g.shape, g.pixel_pitch_mm)
    exact, _ = robot_derived_geometry(g, seed=0, encoder=False, dh_residual_mm=0.0, dh_residual_deg=0.0)
    for key in ("source", "detector", "u", "v"):
        np.testing.assert_allclose(getattr(e, key), getattr(g, key), atol=1e-6)
        np.testing.assert_allclose(getattr(exact, key), getattr(e, key), atol=1e-9)  # the study's construction


def test_from_poses_and_to_poses_refuse_bad_input():
    D = np.eye(4)
    D[:3, 3] = (0.0, 0.0, -500.0)
    S = np.eye(4)
    S[:3, 3] = (0.0, 0.0, 600.0)
    with pytest.raises(ValueError, match=r"detector_poses: expected shape \(n_views, 4, 4\)"):
        Geometry.from_poses(S, D[:3], (4, 4), 1.0)
    with pytest.raises(ValueError, match="detector_poses: expected 1 poses"):
        Geometry.from_poses(S, np.stack([D, D]), (4, 4), 1.0)
    sheared = D.copy()
    sheared[0, 1] = 0.1
    with pytest.raises(ValueError, match="not orthonormal in view 0"):
        Geometry.from_poses(S, sheared, (4, 4), 1.0)
    bottom = S.copy()
    bottom[3, 0] = 1.0
    with pytest.raises(ValueError, match="source_poses: bottom row"):
        Geometry.from_poses(bottom, D, (4, 4), 1.0)
    nan = S.copy()
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="source_poses: contains non-finite"):
        Geometry.from_poses(nan, D, (4, 4), 1.0)
    with pytest.raises(ValueError, match="pitch"):
        Geometry.from_poses(S, D, (4, 4), (1.0, -1.0))
    with pytest.raises(ValueError, match="pitch"):
        Geometry.from_poses(S, D, (4, 4), (1.0, 2.0, 3.0))
    skewed = Geometry((0, 0, 600.0), (0, 0, -500.0), (1.0, 0, 0), (0.1, 1.0, 0), (4, 4))
    with pytest.raises(ValueError, match="not perpendicular in view 0"):
        skewed.to_poses()
