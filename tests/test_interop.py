"""Geometry interop (cbct.interop): ASTRA dicts, RTK parameters/XML/matrices, projection-matrix
files.  Against RTK itself where ``itk-rtk`` is installed: its rotation and projection matrices,
its analytic (ray-ellipsoid) and Joseph forward projections of an RTK-described geometry equal
ours through the conversion, and XML files cross both ways."""

from __future__ import annotations


import numpy as np
import pytest

import phantoms
from cbct import VolumeGrid, circular_geometry
from cbct.interop import (astra_projections, astra_vol_geom, from_astra, from_astra_projections, from_rtk, from_tigre, to_tigre,
                          grid_from_astra, read_projection_matrices, read_rtk_geometry, rtk_matrices, to_astra, to_rtk,
                          write_projection_matrices, write_rtk_geometry)


from _helpers import installed as _installed  # noqa: E402


HAVE_RTK = _installed("itk-rtk")
needs_rtk = pytest.mark.skipif(not HAVE_RTK, reason="itk-rtk not installed (optional reference: pip install itk-rtk)")
pytestmark = pytest.mark.filterwarnings("ignore:builtin type [sS]wig.* has no __module__ attribute:DeprecationWarning")

FIELDS = ("sid", "sdd", "gantry_deg", "projection_offset_x", "projection_offset_y", "out_of_plane_deg", "in_plane_deg",
          "source_offset_x", "source_offset_y")
SHAPE, SPACING, ORIGIN = (20, 24), (2.0, 2.5), (-20.0, -30.0)  # an off-centre projection image origin


def _params(n=5, seed=0):
    rng = np.random.default_rng(seed)
    return dict(sid=rng.uniform(500, 700, n), sdd=rng.uniform(900, 1100, n), gantry_deg=rng.uniform(0, 360, n),
                projection_offset_x=rng.uniform(-5, 5, n), projection_offset_y=rng.uniform(-5, 5, n),
                out_of_plane_deg=rng.uniform(-10, 10, n), in_plane_deg=rng.uniform(-10, 10, n),
                source_offset_x=rng.uniform(-3, 3, n), source_offset_y=rng.uniform(-3, 3, n))


# -- ASTRA ---------------------------------------------------------------------------------------

def test_astra_cone_is_our_circle_at_beta_theta_minus_90():
    theta = np.linspace(0, 2 * np.pi, 7, endpoint=False)
    g = from_astra({"type": "cone", "DetectorSpacingX": 0.4, "DetectorSpacingY": 0.8, "DetectorRowCount": 6,
                    "DetectorColCount": 9, "ProjectionAngles": theta, "DistanceOriginSource": 600.0,
                    "DistanceOriginDetector": 400.0})
    ours = circular_geometry(theta - np.pi / 2, 600.0, 1000.0, (0.4, 0.8), (6, 9))
    np.testing.assert_allclose(g.to_cone_vec(), ours.to_cone_vec(), atol=1e-9)
    vec = to_astra(ours)
    assert vec["type"] == "cone_vec" and (vec["DetectorRowCount"], vec["DetectorColCount"]) == (6, 9)
    assert from_astra(vec) == ours


def test_astra_volume_and_data_layout():
    grid = VolumeGrid((4, 5, 6), (0.5, 1.0, 2.0), (-1.25, 3.0, 10.0))
    vol = astra_vol_geom(grid)
    # create_vol_geom(cols, rows, slices, minx, maxx, ...): outer faces of the voxels
    assert (vol["GridColCount"], vol["GridRowCount"], vol["GridSliceCount"]) == (6, 5, 4)
    assert vol["option"]["WindowMinX"] == pytest.approx(-1.5) and vol["option"]["WindowMaxX"] == pytest.approx(1.5)
    assert vol["option"]["WindowMinZ"] == pytest.approx(9.0) and vol["option"]["WindowMaxZ"] == pytest.approx(17.0)
    assert grid_from_astra(vol) == grid
    p = np.arange(2 * 3 * 4).reshape(2, 3, 4)
    assert astra_projections(p).shape == (3, 2, 4) and astra_projections(p)[1, 0, 2] == p[0, 1, 2]
    np.testing.assert_array_equal(from_astra_projections(astra_projections(p)), p)


# -- RTK without RTK ------------------------------------------------------------------------------

def test_rtk_circle_matches_the_documented_convention():
    a = np.deg2rad([0.0, 30.0, 200.0])
    g = from_rtk({"sid": 600.0, "sdd": 1000.0, "gantry_deg": np.rad2deg(a)}, (3, 5), (1.0, 2.0))
    np.testing.assert_allclose(g.source, 600 * np.stack([np.sin(a), 0 * a, np.cos(a)], 1), atol=1e-9)
    np.testing.assert_allclose(g.u, np.stack([np.cos(a), 0 * a, -np.sin(a)], 1), atol=1e-12)
    np.testing.assert_allclose(g.v, [[0, 2.0, 0]] * 3, atol=1e-12)
    np.testing.assert_allclose(g.detector, -400 * np.stack([np.sin(a), 0 * a, np.cos(a)], 1), atol=1e-9)


def test_rtk_parameters_round_trip_and_matrices_agree_with_ours():
    params = _params()
    g = from_rtk(params, SHAPE, SPACING, ORIGIN)
    back = to_rtk(g, ORIGIN)
    for f in FIELDS:
        np.testing.assert_allclose(back[f], params[f], atol=1e-9, err_msg=f)
    # RTK's matrices give detector mm from the image origin; ours give pixel indices
    points = np.random.default_rng(1).uniform(-50, 50, (10, 3))
    hom = np.c_[points, np.ones(10)]
    rtk_uvw = np.einsum("nij,pj->npi", rtk_matrices(params), hom)
    our_ijw = np.einsum("nij,pj->npi", g.to_matrices(), hom)
    np.testing.assert_allclose(rtk_uvw[..., 0] / rtk_uvw[..., 2], ORIGIN[0] + SPACING[0] * our_ijw[..., 0] / our_ijw[..., 2],
                               atol=1e-9)
    np.testing.assert_allclose(rtk_uvw[..., 1] / rtk_uvw[..., 2], ORIGIN[1] + SPACING[1] * our_ijw[..., 1] / our_ijw[..., 2],
                               atol=1e-9)


def test_rtk_refuses_detectors_it_cannot_describe():
    g = circular_geometry([0.0, 1.0], 600, 1000, 1.0, (4, 4))
    with pytest.raises(ValueError, match="mirrored detector"):
        to_rtk(g.with_poses(u=-g.u))
    with pytest.raises(ValueError, match="not perpendicular"):
        to_rtk(g.with_poses(u=g.u + 0.1 * g.v))
    with pytest.raises(ValueError, match="one spacing for the whole projection stack"):
        to_rtk(g.with_poses(u=g.u * np.array([[1.0], [1.1]])))


def test_rtk_xml_round_trip_and_bad_files(tmp_path):
    g = from_rtk(_params(), SHAPE, SPACING, ORIGIN)
    write_rtk_geometry(tmp_path / "g.xml", g, ORIGIN)
    back = read_rtk_geometry(tmp_path / "g.xml", SHAPE, SPACING, ORIGIN, expected_count=5)
    np.testing.assert_allclose(back.to_cone_vec(), g.to_cone_vec(), atol=1e-9)
    with pytest.raises(ValueError, match=r"g\.xml: 5 projections, expected 6 \(one per image\)"):
        read_rtk_geometry(tmp_path / "g.xml", SHAPE, SPACING, expected_count=6)
    text = (tmp_path / "g.xml").read_text()
    start = text.index("<GantryAngle>") + len("<GantryAngle>")
    (tmp_path / "bad.xml").write_text(text[:start] + "1" + text[start:])  # an angle that its matrix contradicts
    with pytest.raises(ValueError, match=r"bad\.xml: projection 0 <Matrix> disagrees"):
        read_rtk_geometry(tmp_path / "bad.xml", SHAPE, SPACING)
    (tmp_path / "other.xml").write_text("<geometry/>")
    with pytest.raises(ValueError, match="expected <RTKThreeDCircularGeometry>"):
        read_rtk_geometry(tmp_path / "other.xml", SHAPE, SPACING)


def test_projection_matrix_files(tmp_path):
    g = circular_geometry(np.linspace(0, 2, 4), 600, 1000, (0.5, 0.7), (6, 8))
    write_projection_matrices(tmp_path / "P.txt", g)
    back = read_projection_matrices(tmp_path / "P.txt", g.shape, source_to_detector_mm=1000.0, expected_count=4)
    np.testing.assert_allclose(back.to_cone_vec(), g.to_cone_vec(), atol=1e-8)
    # one line of 12 numbers per view reads the same
    np.savetxt(tmp_path / "P12.txt", g.to_matrices().reshape(4, 12))
    np.testing.assert_allclose(read_projection_matrices(tmp_path / "P12.txt", g.shape).to_matrices(), g.to_matrices(),
                               rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match=r"P\.txt: 4 projection matrices, expected 5"):
        read_projection_matrices(tmp_path / "P.txt", g.shape, expected_count=5)


# -- against RTK ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rtk_scan():
    import itk
    from itk import RTK as rtk

    params = _params()
    geometry = rtk.ThreeDCircularProjectionGeometry.New()
    for k in range(len(params["sid"])):
        geometry.AddProjection(*[float(params[f][k]) for f in FIELDS])
    image = itk.Image[itk.F, 3]
    source = rtk.ConstantImageSource[image].New()
    source.SetOrigin([ORIGIN[0], ORIGIN[1], 0.0])
    source.SetSpacing([SPACING[0], SPACING[1], 1.0])
    source.SetSize([SHAPE[1], SHAPE[0], len(params["sid"])])
    source.SetConstant(0.0)
    return itk, rtk, image, params, geometry, source


def _rtk_matrix(itk, geometry, k):
    return np.array(itk.array_from_vnl_matrix(geometry.GetMatrix(k).GetVnlMatrix().as_matrix()))


@needs_rtk
def test_rtk_matrices_are_rtks(rtk_scan):
    itk, rtk, image, params, geometry, source = rtk_scan
    ours = rtk_matrices(params)
    for k in range(len(params["sid"])):
        np.testing.assert_allclose(_rtk_matrix(itk, geometry, k), ours[k], rtol=1e-12, atol=1e-9)


@needs_rtk
def test_rtk_analytic_projection_equals_ours(rtk_scan):
    itk, rtk, image, params, geometry, source = rtk_scan
    ellipsoid = rtk.RayEllipsoidIntersectionImageFilter[image, image].New()
    ellipsoid.SetInput(source.GetOutput())
    ellipsoid.SetGeometry(geometry)
    ellipsoid.SetDensity(0.02)
    ellipsoid.SetAxis([30.0, 30.0, 30.0])
    ellipsoid.SetCenter([5.0, -3.0, 2.0])
    ellipsoid.Update()
    theirs = itk.array_from_image(ellipsoid.GetOutput())
    ours = phantoms.ball(30.0, 0.02, (5.0, -3.0, 2.0)).line_integrals(from_rtk(params, SHAPE, SPACING, ORIGIN),
                                                                        device="cpu")
    assert theirs.max() > 1.0  # the ball is on the detector
    np.testing.assert_allclose(ours, theirs, atol=2e-5)


@needs_rtk
def test_rtk_joseph_projection_equals_ours(rtk_scan):
    from cbct import Projector

    itk, rtk, image, params, geometry, source = rtk_scan
    grid = VolumeGrid((24, 26, 28), (2.0, 2.0, 2.0), (-27.0, -25.0, -23.0))
    z, y, x = np.meshgrid(*grid.axes_mm()[::-1], indexing="ij")
    volume = (0.02 * np.exp(-((x - 4) ** 2 + (y + 2) ** 2 + (z - 1) ** 2) / (2 * 9.0 ** 2))).astype(np.float32)
    vol = itk.image_from_array(volume)
    vol.SetSpacing([float(s) for s in grid.voxel_size_mm])
    vol.SetOrigin([float(o) for o in grid.origin_mm])
    joseph = rtk.JosephForwardProjectionImageFilter[image, image].New()
    joseph.SetInput(0, source.GetOutput())
    joseph.SetInput(1, vol)
    joseph.SetGeometry(geometry)
    joseph.Update()
    theirs = itk.array_from_image(joseph.GetOutput())
    g = from_rtk(params, SHAPE, SPACING, ORIGIN)
    ours = Projector(g, grid, method="joseph", device="cpu")(volume)
    assert theirs.max() > 0.3
    # two discretisations of the trilinear interpolant (RTK samples once per plane, ours twice): they
    # differ by ~0.3% of the peak; a quarter-pixel error in the conversion would be several times that
    tolerance = 4e-3 * theirs.max()
    np.testing.assert_allclose(ours, theirs, atol=tolerance)
    shifted = Projector(g.with_poses(detector=g.detector + 0.25 * g.u), grid, method="joseph", device="cpu")(volume)
    assert np.abs(shifted - theirs).max() > 2 * tolerance


@needs_rtk
def test_rtk_reads_our_xml_and_we_read_rtks(rtk_scan, tmp_path):
    itk, rtk, image, params, geometry, source = rtk_scan
    g = from_rtk(params, SHAPE, SPACING, ORIGIN)
    write_rtk_geometry(tmp_path / "ours.xml", g, ORIGIN)
    reader = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
    reader.SetFilename(str(tmp_path / "ours.xml"))
    reader.GenerateOutputInformation()
    read = reader.GetOutputObject()
    for k in range(5):
        np.testing.assert_allclose(_rtk_matrix(itk, read, k), _rtk_matrix(itk, geometry, k), rtol=1e-9, atol=1e-7)
    writer = rtk.ThreeDCircularProjectionGeometryXMLFileWriter.New()
    writer.SetFilename(str(tmp_path / "rtk.xml"))
    writer.SetObject(geometry)
    writer.WriteFile()
    theirs = read_rtk_geometry(tmp_path / "rtk.xml", SHAPE, SPACING, ORIGIN, expected_count=5)
    np.testing.assert_allclose(theirs.to_cone_vec(), g.to_cone_vec(), atol=1e-6)


# -- TIGRE (its kernels' formulas, computeDeltas_Siddon; TIGRE itself needs CUDA and is not run) ----

def test_tigre_circle_is_ours_with_rows_downwards():
    alpha = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    geo = {"DSD": 1000.0, "DSO": 600.0, "nDetector": (6, 9), "dDetector": (0.8, 0.4), "angles": alpha,
           "offDetector": (0.0, 0.0)}
    g = from_tigre(geo)
    ours = circular_geometry(alpha, 600.0, 1000.0, (0.4, 0.8), (6, 9))
    np.testing.assert_allclose(g.source, ours.source, atol=1e-9)
    np.testing.assert_allclose(g.detector, ours.detector, atol=1e-9)
    np.testing.assert_allclose(g.u, ours.u, atol=1e-12)
    np.testing.assert_allclose(g.v, -ours.v, atol=1e-12)  # TIGRE's row index runs along -z
    # TIGRE's first pixel (u index 0, v index 0) is at (-(DSD-DSO), dU (0.5 - nU/2) + offU, dV (nV/2 - 0.5) + offV)
    geo["offDetector"] = (1.5, -2.0)  # (V, U)
    g = from_tigre(dict(geo, angles=[0.0]))
    np.testing.assert_allclose(g.pixel_centres(0)[0, 0], [-400.0, 0.4 * (0.5 - 4.5) - 2.0, 0.8 * (3 - 0.5) + 1.5],
                               atol=1e-9)


def test_tigre_round_trip_with_tilts_and_offsets():
    rng = np.random.default_rng(3)
    n = 5
    geo = {"DSD": rng.uniform(900, 1100, n), "DSO": rng.uniform(500, 700, n), "nDetector": (20, 24),
           "dDetector": (2.5, 2.0), "offDetector": rng.uniform(-5, 5, (n, 2)), "rotDetector": rng.uniform(-0.1, 0.1, (n, 3)),
           "angles": np.stack([rng.uniform(0, 2 * np.pi, n), rng.uniform(-0.2, 0.2, n), np.zeros(n)], 1)}
    g = from_tigre(geo)
    back = to_tigre(g)
    for key in ("DSD", "DSO", "offDetector", "rotDetector", "angles"):
        np.testing.assert_allclose(np.mod(back[key] + np.pi, 2 * np.pi) - np.pi if key == "angles" else back[key],
                                   np.mod(geo[key] + np.pi, 2 * np.pi) - np.pi if key == "angles" else geo[key],
                                   atol=1e-9, err_msg=key)
    np.testing.assert_allclose(from_tigre(back).to_cone_vec(), g.to_cone_vec(), atol=1e-9)
    with pytest.raises(ValueError, match="offOrigin"):
        from_tigre(dict(geo, offOrigin=(1.0, 0.0, 0.0)))
