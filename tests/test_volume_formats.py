"""MetaImage / NRRD / NIfTI volumes (cbct.volume_formats) in ITK's conventions (those of cbct.VolumeGrid): read
back by the library itself and by ITK, and a point at a known mm position lands on the right
voxel."""

from __future__ import annotations

import numpy as np
import pytest

from cbct import VolumeGrid, io

GRID = VolumeGrid((5, 6, 7), (0.5, 0.75, 1.25), (-3.0, 10.0, 2.5))  # anisotropic, off-centre: x, y, z all differ


def _volume():
    return np.arange(np.prod(GRID.shape), dtype=np.float32).reshape(GRID.shape) * 0.25


def _have(module):
    try:
        __import__(module)
    except ImportError:
        return False
    return True


FORMATS = [pytest.param(".nrrd", marks=pytest.mark.skipif(not _have("nrrd"), reason="pynrrd not installed")),
           pytest.param(".nii", marks=pytest.mark.skipif(not _have("nibabel"), reason="nibabel not installed")),
           pytest.param(".nii.gz", marks=pytest.mark.skipif(not _have("nibabel"), reason="nibabel not installed")),
           pytest.param(".mha", marks=pytest.mark.skipif(not _have("SimpleITK"), reason="SimpleITK not installed")),
           pytest.param(".mhd", marks=pytest.mark.skipif(not _have("SimpleITK"), reason="SimpleITK not installed"))]


@pytest.mark.parametrize("ext", FORMATS)
def test_round_trip_and_streamed_writer(tmp_path, ext):
    path = tmp_path / f"vol{ext}"
    io.write_volume(path, _volume(), GRID)
    volume, grid = io.read_volume(path)
    np.testing.assert_array_equal(volume, _volume())
    assert grid == GRID and io.volume_file_shape(path) == GRID.shape
    # slab by slab through volume_writer gives the same file contents
    path2 = tmp_path / f"slabs{ext}"
    with io.volume_writer(path2, GRID, compression=True) as out:
        out.write(0, _volume()[:2])
        out.write(2, _volume()[2:])
    with io.open_volume_reader(path2) as reader:
        np.testing.assert_array_equal(reader.read(1, 4), _volume()[1:4])
        assert reader.grid == GRID
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temporaries left


def _mm_point_voxel():
    """A point at a known mm position and the voxel (z, y, x) whose centre it is."""
    index_xyz = np.array([4, 1, 3])
    point = np.asarray(GRID.origin_mm) + index_xyz * np.asarray(GRID.voxel_size_mm)
    return point, tuple(index_xyz[::-1])


def test_nrrd_header_read_by_pynrrd(tmp_path):
    nrrd = pytest.importorskip("nrrd")
    io.write_volume(tmp_path / "v.nrrd", _volume(), GRID)
    data, header = nrrd.read(str(tmp_path / "v.nrrd"))  # Fortran order: data[x, y, z]
    assert header["space"] == "left-posterior-superior"
    np.testing.assert_allclose(header["space directions"], np.diag(GRID.voxel_size_mm))
    np.testing.assert_allclose(header["space origin"], GRID.origin_mm)
    point, (k, j, i) = _mm_point_voxel()
    index = np.linalg.solve(header["space directions"].T, point - header["space origin"])
    np.testing.assert_allclose(index, [i, j, k], atol=1e-9)
    assert data[i, j, k] == _volume()[k, j, i]


def test_nifti_is_ras_as_itk_writes_it(tmp_path):
    nib = pytest.importorskip("nibabel")
    io.write_volume(tmp_path / "v.nii.gz", _volume(), GRID)
    image = nib.load(str(tmp_path / "v.nii.gz"))
    point, (k, j, i) = _mm_point_voxel()
    ras = point * np.array([-1, -1, 1])  # nibabel shows x and y negated (RAS)
    index = np.linalg.solve(image.affine[:3, :3], ras - image.affine[:3, 3])
    np.testing.assert_allclose(index, [i, j, k], atol=1e-9)
    assert np.asarray(image.dataobj)[i, j, k] == _volume()[k, j, i]
    assert int(image.header["qform_code"]) == 1 and int(image.header["sform_code"]) == 1


@pytest.mark.parametrize("ext", [".nrrd", ".nii", ".nii.gz", ".mha", ".mhd"])
def test_itk_reads_the_same_physical_positions(tmp_path, ext):
    """ITK (SimpleITK) reads every format we write: spacing, origin, identity direction, and the
    voxel at a known mm position holds the right value."""
    sitk = pytest.importorskip("SimpleITK")
    if ext == ".nrrd":
        pytest.importorskip("nrrd")
    if ext.startswith(".nii"):
        pytest.importorskip("nibabel")
    path = tmp_path / f"v{ext}"
    io.write_volume(path, _volume(), GRID)
    image = sitk.ReadImage(str(path))
    np.testing.assert_allclose(image.GetSpacing(), GRID.voxel_size_mm, rtol=1e-6)
    np.testing.assert_allclose(image.GetOrigin(), GRID.origin_mm, atol=1e-5)
    np.testing.assert_allclose(np.reshape(image.GetDirection(), (3, 3)), np.eye(3), atol=1e-6)
    point, voxel = _mm_point_voxel()
    index = image.TransformPhysicalPointToIndex(tuple(point))
    assert tuple(index[::-1]) == voxel
    assert image.GetPixel(index) == _volume()[voxel]


def test_flipped_axes_are_made_identity_and_oblique_refused(tmp_path):
    nrrd = pytest.importorskip("nrrd")
    # a RAS-space NRRD (as some tools write): same voxels, x and y stored reversed in LPS terms
    volume = _volume()
    header = {"space": "right-anterior-superior", "space directions": np.diag(GRID.voxel_size_mm),
              "space origin": np.array([1.0, 2.0, 3.0])}
    nrrd.write(str(tmp_path / "ras.nrrd"), volume, header, index_order="C")
    got, grid = io.read_volume(tmp_path / "ras.nrrd")
    # voxel (k, j, i) of the file is at LPS (-(1 + i dx), -(2 + j dy), 3 + k dz)
    point = np.array([-(1 + 2 * 0.5), -(2 + 3 * 0.75), 3 + 1 * 1.25])
    idx = np.round(grid.world_to_index(point[None])[0]).astype(int)  # (x, y, z)
    assert got[idx[2], idx[1], idx[0]] == volume[1, 3, 2]
    oblique = dict(header, **{"space": "left-posterior-superior",
                              "space directions": np.array([[0.5, 0.1, 0], [0, 0.75, 0], [0, 0, 1.25]])})
    nrrd.write(str(tmp_path / "oblique.nrrd"), volume, oblique, index_order="C")
    with pytest.raises(ValueError, match=r"oblique.nrrd: direction .* is not axis-aligned"):
        io.read_volume(tmp_path / "oblique.nrrd")


@pytest.mark.parametrize("ext", [".nrrd", ".nii", ".mha", ".mhd"])
def test_header_disagreeing_with_its_data_is_one_line(tmp_path, ext):
    pytest.importorskip({".nrrd": "nrrd", ".nii": "nibabel"}.get(ext, "SimpleITK"))
    path = tmp_path / f"short{ext}"
    io.write_volume(path, _volume(), GRID)
    data_file = path.with_suffix(".raw") if ext == ".mhd" else path
    data = data_file.read_bytes()
    data_file.write_bytes(data[:-40])  # the header promises 5 x 6 x 7 floats; fewer follow
    with pytest.raises(ValueError) as info:
        io.read_volume(path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


def test_projections_refused_in_volume_formats(tmp_path):
    from cbct import circular_geometry

    g = circular_geometry([0.0], 100, 150, 1.0, (2, 3))
    with pytest.raises(ValueError, match="files hold volumes"):
        io.write_projections(tmp_path / "p.nrrd", np.zeros((1, 2, 3), np.float32), g)


# -- provenance in the headers ---------------------------------------------------------------------

ATTRS = {
    "command": "cbct backproject",
    "config_file": "/lab/scans/scan.cfg",
    # a config as users write them: several lines, a backslash (a Windows path), non-ASCII text
    "config_text": "input file volume: C:\\scans\\views\noutput file: out.nrrd\n# detector 0.388 mm, 20 \u00b0C\n",
    "geometry": "12 views on a circle, angles 0..330 deg, source-isocentre 100 mm; volume 16^3 of 1 mm",
    "device": "cpu",
}


def _expected_record():
    import cbct

    return {"cbct_version": cbct.__version__, **ATTRS}


def _check_record(record):
    assert record is not None
    for key, value in _expected_record().items():
        assert record[key] == value, key
    assert record["created_utc"].startswith("20") and record["warp_version"]


@pytest.mark.parametrize("ext", FORMATS)
@pytest.mark.parametrize("streamed", [False, True])
def test_provenance_read_back_by_the_format_library_and_itk(tmp_path, ext, streamed):
    """The record (versions, command, config text, geometry) in each header, read back by the
    format's reference library, by ITK, and by cbct; ITK still reads the grid."""
    from cbct.volume_formats import PROVENANCE_KEY, read_itk_provenance

    path = tmp_path / f"v{ext}"
    if streamed:
        with io.volume_writer(path, GRID, attrs=ATTRS) as out:
            out.write(0, _volume())
    else:
        io.write_volume(path, _volume(), GRID, attrs=ATTRS)
    _check_record(read_itk_provenance(path))
    summary = f"cbct {_expected_record()['cbct_version']}, cbct backproject scan.cfg, 20"
    if ext == ".nrrd":
        import nrrd

        header = nrrd.read_header(str(path))
        # the NRRD spec's key/value escaping (backslash, newline), undone here by hand
        raw = header[PROVENANCE_KEY]
        assert "\n" not in raw and "C:" + "\\" * 4 + "scans" in raw  # JSON's \\ escaped again: 4
        import json

        _check_record(json.loads(raw.replace("\\\\", "\0").replace("\\n", "\n").replace("\0", "\\")))
        assert header["content"].startswith(summary)
    elif ext.startswith(".nii"):
        import json

        import nibabel

        image = nibabel.load(str(path))
        assert bytes(image.header["descrip"]).decode().startswith(summary)
        (comment,) = [e for e in image.header.extensions if e.get_code() == 6]  # NIFTI_ECODE_COMMENT
        _check_record(json.loads(comment.get_content()))
    sitk = pytest.importorskip("SimpleITK")
    import json

    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    image = reader.Execute()
    np.testing.assert_allclose(image.GetSpacing(), GRID.voxel_size_mm, rtol=1e-6)
    np.testing.assert_allclose(image.GetOrigin(), GRID.origin_mm, atol=1e-5)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image), _volume())
    if ext.startswith(".nii"):
        assert image.GetMetaData("descrip").startswith(summary)
    else:  # NRRD key/value pairs and MetaImage fields land in ITK's metadata dictionary
        _check_record(json.loads(image.GetMetaData(PROVENANCE_KEY)))


def test_metaimage_provenance_fits_metaio_line_limit(tmp_path):
    """A config text past MetaIO's ~32 KB header line would make the .mha unreadable by ITK:
    it is replaced by a note of its length, the rest of the record kept."""
    sitk = pytest.importorskip("SimpleITK")
    from cbct.volume_formats import read_itk_provenance

    attrs = dict(ATTRS, config_text="# a long comment\n" * 3000)  # 51 000 characters
    io.write_volume(tmp_path / "v.mha", _volume(), GRID, attrs=attrs)
    image = sitk.ReadImage(str(tmp_path / "v.mha"))
    np.testing.assert_allclose(image.GetSpacing(), GRID.voxel_size_mm, rtol=1e-6)
    record = read_itk_provenance(tmp_path / "v.mha")
    assert record["config_text"] == "(omitted: 51000 characters, past the header's field limit)"
    assert record["geometry"] == ATTRS["geometry"] and record["command"] == ATTRS["command"]
    # NRRD and NIfTI have no such limit: the whole text is kept
    io.write_volume(tmp_path / "v.nrrd", _volume(), GRID, attrs=attrs)
    assert read_itk_provenance(tmp_path / "v.nrrd")["config_text"] == attrs["config_text"]
