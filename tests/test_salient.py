"""Salient views from a prior (dissertation ch. 4) and the Tuy-coverage alternative.

Truths used: the cube's geometry (its face normals and face distances, the dissertation's own
example), a rotated cube (normals = the rotation's columns), the closed form of Tuy coverage for
a point above a circular trajectory, a direct per-plane loop, and cbct.circular_geometry's view.
"""

import numpy as np
import pytest

from planning import salient
from planning.salient import hough_clusters, edge_points, salient_views, sphere_directions, view_poses


def _cube(n=40, size=2.0, half=20.0, rotation=np.eye(3), supersample=2):
    """Voxelised cube of half-width ``half`` mm (partial volumes by supersampling), centred grid."""
    ax = (np.arange(n * supersample) - (n * supersample - 1) / 2) * size / supersample
    Z, Y, X = np.meshgrid(ax, ax, ax, indexing="ij")
    local = np.stack([X, Y, Z], axis=-1) @ rotation  # world -> cube coordinates (R^T x)
    inside = np.all(np.abs(local) <= half, axis=-1).astype(float)
    s = supersample
    return inside.reshape(n, s, n, s, n, s).mean(axis=(1, 3, 5))


def _axis_angles_deg(directions, axes):
    """Angle (deg) from every direction to its nearest axis (sign-free), and that axis' index."""
    c = np.abs(np.asarray(directions) @ np.asarray(axes).T)
    return np.rad2deg(np.arccos(np.clip(c.max(axis=1), -1, 1))), c.argmax(axis=1)


def test_cube_hough_clusters_are_its_six_faces():
    vol = _cube()
    cl = hough_clusters(edge_points(vol, {"voxel_size_mm": 2.0}))
    assert cl.n_clusters == 6
    ang, which = _axis_angles_deg(cl.normals, np.eye(3))
    assert ang.max() < 1.0
    assert sorted(which.tolist()) == [0, 0, 1, 1, 2, 2]
    # two parallel faces per axis, at +-20 mm (the Gaussian-smoothed step's centre; one 2 mm voxel)
    assert np.allclose(np.sort(np.abs(cl.rho_mm)), 20.0, atol=2.0)
    for a in range(3):
        assert sorted(np.sign(cl.rho_mm[which == a] * cl.normals[which == a, a]).tolist()) == [-1.0, 1.0]
    # the six faces are equal: equal votes, and together most of the edge weight (the rest: edges, corners)
    assert np.allclose(cl.weights, cl.weights.mean(), rtol=0.02)
    assert cl.weights.sum() / cl.total_weight > 0.7


@pytest.mark.parametrize("rotated", [False, True])
def test_cube_salient_views_are_its_face_normals(rotated):
    # a generic rotation, so that no face normal is a grid axis
    R = np.eye(3)
    if rotated:
        q, _ = np.linalg.qr(np.array([[0.9, -0.3, 0.2], [0.4, 0.8, -0.1], [0.1, 0.3, 0.95]]))
        R = q * np.sign(np.linalg.det(q))
    vol = _cube(rotation=R)
    cand = sphere_directions(4000)
    res = salient_views(vol, {"voxel_size_mm": 2.0}, 3, candidates=cand)
    ang, which = _axis_angles_deg(res.directions, R.T)  # face normals: the rotation's columns
    # the Fibonacci candidates are 2 deg apart: the nearest candidates to the three face normals
    best_possible, _ = _axis_angles_deg(R.T, cand)
    assert sorted(which.tolist()) == [0, 1, 2]
    assert ang.max() <= best_possible.max() + 2.0
    # each face-normal view grazes four of six faces: 2/3 of the clustered weight
    assert np.allclose(res.scores, 2 / 3, atol=0.06)
    assert np.all(np.diff(res.gains) < 0)  # diminishing returns
    # with the candidates exactly at the normals, those are the answer
    exact = np.concatenate([R.T, -R.T, cand[:50]])
    res = salient_views(vol, {"voxel_size_mm": 2.0}, 3, candidates=exact)
    ang, which = _axis_angles_deg(res.directions, R.T)
    assert ang.max() < 1e-6 and sorted(which.tolist()) == [0, 1, 2]


def test_point_source_tangency_and_gradient_input_agree():
    vol = _cube(n=32)
    grid = {"voxel_size_mm": 2.0}
    g = np.gradient(vol, 2.0)  # (d/dz, d/dy, d/dx)
    a = salient_views(vol, grid, 4, sigma_mm=0)
    b = salient_views(None, grid, 4, gradients=(g[2], g[1], g[0]))
    assert np.array_equal(a.candidate_index, b.candidate_index) and np.allclose(a.scores, b.scores)
    # a source at 60 mm grazes the face at 20 mm when n.d = rho/R, i.e. 19.5 deg off the normal
    # of the view along the other axis: the best single view stays on an axis by symmetry,
    # but scores less than with parallel rays
    far = salient_views(vol, grid, 1, source_distance_mm=1e6)
    near = salient_views(vol, grid, 1, source_distance_mm=60.0)
    assert near.scores[0] < far.scores[0] - 0.2


def test_grid_values_and_errors():
    vol = _cube(n=16, half=8.0)
    with pytest.raises(ValueError, match="^method:"):
        salient_views(vol, {"voxel_size_mm": 1.0}, 3, method="nope")
    with pytest.raises(ValueError, match="^n_views:"):
        salient_views(vol, {"voxel_size_mm": 1.0}, 0)
    with pytest.raises(ValueError, match="^grid:"):
        salient_views(vol, "bad", 3)
    with pytest.raises(ValueError, match="^source_distance_mm: required"):
        salient_views(vol, {"voxel_size_mm": 1.0}, 3, method="tuy")
    with pytest.raises(ValueError, match="no edges"):
        salient_views(np.ones((8, 8, 8)), {"voxel_size_mm": 1.0}, 3)
    # a (voxel size, origin) pair, and an object with the attributes (as cbct.VolumeGrid has), give the same
    class G:
        voxel_size_mm, origin_mm = (2.0, 2.0, 2.0), (-15.0, -15.0, -15.0)

    a = salient_views(vol, G(), 2)
    b = salient_views(vol, ((2.0, 2.0, 2.0), None), 2)
    assert np.array_equal(a.candidate_index, b.candidate_index)


def test_tuy_coverage_of_a_circle_matches_the_closed_form():
    # one bright voxel at height h above the circle of sources (radius R about z): the plane through
    # it with unit normal a at angle theta from z comes within h cos(theta) - R sin(theta) of the
    # circle (0 when it cuts it), so with tolerance tol the covered fraction of normals uniform on
    # the half-sphere (cos(theta) uniform) is the root c0 of h c - R sqrt(1 - c^2) = tol
    n, size, R, tol = 9, 10.0, 100.0, 2.0
    vol = np.zeros((n, n, n))
    vol[8, 4, 4] = 1.0  # z = +40 mm
    h = 40.0
    beta = np.deg2rad(np.arange(0, 360, 0.5))  # 0.87 mm apart on the circle, well inside tol
    circle = np.stack([np.cos(beta), np.sin(beta), 0 * beta], axis=1)
    res = salient_views(vol, {"voxel_size_mm": size}, 720, method="tuy", candidates=circle, source_distance_mm=R,
                        n_plane_normals=4000, tuy_tolerance_mm=tol, min_separation_deg=0.25)
    assert res.n_views == 720
    c = np.linspace(0, 1, 200001)
    c0 = c[np.flatnonzero(h * c - R * np.sqrt(1 - c * c) <= tol)[-1]]
    assert res.coverage == pytest.approx(c0, abs=0.002)
    # a direct loop over planes for a few views: the covered fraction of the chosen set
    some = salient_views(vol, {"voxel_size_mm": size}, 5, method="tuy", candidates=circle, source_distance_mm=R,
                         n_plane_normals=300, tuy_tolerance_mm=3.0)
    normals = sphere_directions(300, hemisphere=True)
    p = np.array([0.0, 0.0, h])
    covered = 0
    for a in normals:
        covered += any(abs(a @ (R * d - p)) <= 3.0 for d in some.directions)
    assert some.coverage == pytest.approx(covered / len(normals), abs=1e-12)
    assert np.sum(some.gains) == pytest.approx(some.coverage, abs=1e-12)


def test_view_poses_match_the_spec_circle():
    beta = np.deg2rad([0.0, 30.0, -90.0, 200.0])
    d = np.stack([np.cos(beta), np.sin(beta), 0 * beta], axis=1)
    src, frames = view_poses(d, 647.7, 520.7)
    assert np.allclose(src, 647.7 * d)
    assert np.allclose(frames[:, :3, 3], -520.7 * d)
    assert np.allclose(frames[:, :3, 0], np.stack([-np.sin(beta), np.cos(beta), 0 * beta], axis=1))
    assert np.allclose(frames[:, :3, 1], [0, 0, 1])
    R = frames[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3)) and np.allclose(np.linalg.det(R), 1.0)
    # along the up axis the row axis falls back to x, still a proper frame facing the source
    src, frames = view_poses([[0, 0, 1.0]], 600.0, 400.0)
    assert np.allclose(frames[0, :3, 2], [0, 0, 1]) and np.isclose(np.linalg.det(frames[0, :3, :3]), 1.0)


def test_sphere_directions_are_unit_and_even():
    d = sphere_directions(500)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.allclose(d.mean(axis=0), 0.0, atol=0.01)
    h = sphere_directions(100, hemisphere=True)
    assert np.all(h[:, 2] >= 0)
    assert salient.METHODS == ("hough", "tuy")
