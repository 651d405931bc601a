"""Data I/O, the appendix config file and the backproject / project / phantom commands.

Truths used: byte-level decoding with ``struct``/numpy of what the appendix and ImageJ
specify, independent readers and writers (h5py directly, ImageIO's TIFF reader, ``np.savetxt``
/ ``np.loadtxt`` for ASTRA-style text), hand-computed display windows, analytic chord lengths
of a ball, and the phantom itself for the end-to-end reconstructions.
"""

from __future__ import annotations

import json
import os
import stat
import struct
import subprocess
import sys
import warnings

import numpy as np
import pytest

import cbct
from cbct import io
from cbct.cli import main
from cbct.config import load_config, parse_config
from cbct.geometry import Geometry, VolumeGrid, circular_geometry

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# where the cbct under test comes from (the installed copy, or this tree): subprocesses use the same
PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(io.__file__)))
APPENDIX_CFG = os.path.join(REPO, "examples", "appendix.cfg")


def _has(name: str) -> bool:
    try:
        getattr(cbct, name)
        return True
    except (AttributeError, ImportError):
        return False


def _has_phantoms() -> bool:
    try:
        import phantoms

        return hasattr(phantoms, "shepp_logan_3d")
    except ImportError:
        return False


needs_fdk = pytest.mark.skipif(not _has("fdk"), reason="cbct.fdk has not landed in this branch yet")
needs_projector = pytest.mark.skipif(not _has("forward_project"), reason="cbct.forward_project has not landed yet")
needs_phantoms = pytest.mark.skipif(not _has_phantoms(), reason="phantoms.shepp_logan_3d has not landed yet")


def _bits(a):
    """Bit patterns, so NaN payloads and signed zeros count in 'bit-exact'."""
    a = np.asarray(a)
    return a.view({4: np.uint32, 8: np.uint64}[a.dtype.itemsize])


def _awkward_float32(rng, shape):
    """Random float32 including NaN, +-inf, -0.0 and subnormals."""
    a = rng.normal(size=shape).astype(np.float32)
    flat = a.reshape(-1)
    flat[:6] = [np.nan, np.inf, -np.inf, -0.0, np.float32(1e-45), np.float32(-3e-39)]
    return a


def _random_geometry(rng, n=5, shape=(6, 8)):
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    a = np.cross(dirs, rng.normal(size=(n, 3)))
    a /= np.linalg.norm(a, axis=1)[:, None]
    b = np.cross(dirs, a)
    return Geometry(600 * dirs + rng.normal(size=(n, 3)), -400 * dirs, 0.4 * a + 0.01 * rng.normal(size=(n, 3)), 0.7 * b, shape)


def _no_temp_files(folder):
    left = [f for f in os.listdir(folder) if "cbct-tmp" in f or ".tmp" in f]
    assert not left, f"temporary files left behind: {left}"


# -- raw ----------------------------------------------------------------------------------------
def test_raw_round_trip_is_bit_exact_little_endian(tmp_path):
    rng = np.random.default_rng(0)
    a = _awkward_float32(rng, (3, 4, 5))
    p = tmp_path / "a.raw"
    io.write_raw(p, a)
    data = p.read_bytes()
    assert len(data) == a.size * 4
    # independent decoding: struct '<f' per sample, C order
    decoded = np.array(struct.unpack(f"<{a.size}f", data), dtype=np.float32).reshape(a.shape)
    assert np.array_equal(_bits(decoded), _bits(a))
    b = io.read_raw(p, (3, 4, 5))
    assert b.dtype == np.float32 and np.array_equal(_bits(b), _bits(a))
    m = io.read_raw(p, (3, 4, 5), mmap=True)
    assert np.array_equal(_bits(np.asarray(m)), _bits(a))
    # explicit dtype and offset
    q = tmp_path / "b.raw"
    q.write_bytes(b"HEAD" + np.arange(6, dtype=">u2").tobytes())
    assert io.read_raw(q, (2, 3), ">u2", offset=4).tolist() == [[0, 1, 2], [3, 4, 5]]


def test_raw_size_mismatch_is_reported_before_reading(tmp_path):
    p = tmp_path / "a.raw"
    p.write_bytes(b"\0" * 100)
    with pytest.raises(ValueError, match=r"a\.raw: file has 100 bytes, expected 96 \(2 x 3 x 4 samples of 4 bytes\)"):
        io.read_raw(p, (2, 3, 4))
    with pytest.raises(ValueError, match="does not exist"):
        io.read_raw(tmp_path / "nope.raw", (2,))


@pytest.mark.parametrize("dtype", ["foo", "U4", object, complex, None, "bool", "M8[s]"])
def test_raw_dtype_must_be_integer_or_float(tmp_path, dtype):
    """read_raw(dtype="foo") raised numpy's TypeError without naming dtype; None meant float64."""
    p = tmp_path / "a.raw"
    p.write_bytes(b"\0" * 16)
    message = r"^dtype: expected a numpy integer or float dtype such as '<f4', '<u2' or '>i2', got "
    with pytest.raises(ValueError, match=message):
        io.read_raw(p, (4,), dtype=dtype)
    with pytest.raises(ValueError, match=message):
        io.write_raw(tmp_path / "b.raw", np.zeros(4), dtype=dtype)
    assert not (tmp_path / "b.raw").exists()


def test_write_raw_rejects_complex_data_and_keeps_integer_dtypes(tmp_path):
    with pytest.raises(ValueError, match=r"^array: expected real numbers \(stored as >i2\), got dtype complex128$"):
        io.write_raw(tmp_path / "c.raw", np.array([1 + 2j, 3]), dtype=">i2")
    assert not (tmp_path / "c.raw").exists()
    io.write_raw(tmp_path / "d.raw", np.array([[1, -2], [300, 4]]), dtype=">i2")
    assert (tmp_path / "d.raw").read_bytes() == struct.pack(">4h", 1, -2, 300, 4)


# -- atomic writes ------------------------------------------------------------------------------
def test_atomic_write_keeps_the_old_file_on_failure_and_leaves_no_temp(tmp_path):
    p = tmp_path / "out.raw"
    p.write_bytes(b"good")
    with pytest.raises(RuntimeError):
        with io.atomic_write(p) as f:
            f.write(b"half-writ")
            raise RuntimeError("interrupted")
    assert p.read_bytes() == b"good"
    _no_temp_files(tmp_path)
    with io.atomic_write(p) as f:
        f.write(b"new")
    assert p.read_bytes() == b"new"
    _no_temp_files(tmp_path)
    # a new file gets ordinary permissions (mkstemp would leave 0600)
    q = tmp_path / "fresh.raw"
    io.write_raw(q, np.zeros(3, np.float32))
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(q).st_mode) == 0o666 & ~umask
    with pytest.raises(ValueError, match="output folder .* does not exist"):
        io.write_raw(tmp_path / "missing" / "x.raw", np.zeros(3))


def test_failed_writer_leaves_target_untouched(tmp_path, monkeypatch):
    """An HDF5 write interrupted after the data went out (while writing provenance) changes nothing."""
    p = tmp_path / "vol.h5"
    p.write_bytes(b"previous result")
    grid = VolumeGrid((40, 2, 2), 1.0)

    def interrupted(extra):
        raise KeyboardInterrupt

    monkeypatch.setattr(io, "_provenance", interrupted)
    with pytest.raises(KeyboardInterrupt):
        io.write_volume_h5(p, np.ones(grid.shape, np.float32), grid)
    assert p.read_bytes() == b"previous result"
    _no_temp_files(tmp_path)


# -- HDF5 ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("compression", [None, "gzip"])
def test_hdf5_projections_round_trip_and_layout(tmp_path, compression):
    import h5py

    rng = np.random.default_rng(1)
    g = _random_geometry(rng)
    proj = _awkward_float32(rng, (g.n_views, *g.shape))
    p = tmp_path / "p.h5"
    io.write_projections_h5(p, proj, g, compression=compression, attrs={"command": "test"})
    back, g2 = io.read_projections_h5(p)
    assert np.array_equal(_bits(back), _bits(proj)) and g2 == g
    # the documented layout, read with h5py directly
    with h5py.File(p, "r") as f:
        d = f["projections"]
        assert d.shape == proj.shape and d.dtype == np.dtype("<f4")
        assert d.attrs["units"] == "line integral (mm^-1 * mm)"
        assert d.chunks == (1, *g.shape)
        assert d.compression == compression
        assert tuple(f["geometry"].attrs["detector_shape"]) == g.shape
        for name in ("source", "detector", "u", "v"):
            assert np.array_equal(f["geometry"][name][()], getattr(g, name))
            assert f["geometry"][name].attrs["units"] == "mm"
        assert f.attrs["command"] == "test" and f.attrs["cbct_version"] == cbct.__version__


def test_hdf5_volume_round_trip_with_grid_and_provenance(tmp_path):
    import h5py

    rng = np.random.default_rng(2)
    grid = VolumeGrid((4, 5, 6), (0.25, 0.5, 0.75), (-1.5, 2.0, 3.25))
    vol = _awkward_float32(rng, grid.shape)
    p = tmp_path / "v.h5"
    io.write_volume(p, vol, grid, compression=True, attrs={"config_text": "volume size: 4\n"})
    back, g2 = io.read_volume(p)
    assert np.array_equal(_bits(back), _bits(vol)) and g2 == grid
    with h5py.File(p, "r") as f:
        assert tuple(f["volume"].attrs["voxel_size_mm"]) == (0.25, 0.5, 0.75)
        assert tuple(f["volume"].attrs["origin_mm"]) == (-1.5, 2.0, 3.25)
        assert f["volume"].compression == "gzip"
    assert io.provenance_h5(p)["config_text"] == "volume size: 4\n"
    # wrong files give one-line errors naming the file
    (tmp_path / "x.h5").write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match=r"x\.h5: not an HDF5 file"):
        io.read_volume(tmp_path / "x.h5")
    with pytest.raises(ValueError, match=r"no dataset 'projections'"):
        io.read_projections(p)


# -- TIFF and PNG -------------------------------------------------------------------------------
@pytest.mark.parametrize("compress", [False, True])
def test_tiff_volume_and_projection_stacks_round_trip(tmp_path, compress):
    import imageio.v3 as iio

    rng = np.random.default_rng(3)
    grid = VolumeGrid((3, 7, 9), 0.3, (0.1, -0.2, 7.0))
    vol = _awkward_float32(rng, grid.shape)
    p = tmp_path / "v.tif"
    io.write_volume(p, vol, grid, compression=compress)
    back, g2 = io.read_volume(p)
    assert np.array_equal(_bits(back), _bits(vol)) and g2 == grid
    # an independent reader (ImageIO's tifffile backend) sees 3 float32 pages with the same bits
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pages = np.asarray(iio.imread(p, index=None))
    assert pages.shape == vol.shape and pages.dtype == np.float32
    assert np.array_equal(_bits(pages), _bits(vol))

    geom = _random_geometry(rng, n=4, shape=(5, 6))
    proj = _awkward_float32(rng, (4, 5, 6))
    q = tmp_path / "p.tiff"
    io.write_projections(q, proj, geom, compression=compress)
    back, g3 = io.read_projections(q, (4, 5, 6))
    assert np.array_equal(_bits(back), _bits(proj)) and g3 == geom
    assert io.projections_file_shape(q) == (4, 5, 6)


def test_window_image_and_png_slices(tmp_path):
    import imageio.v3 as iio

    image = np.array([[-1.0, 0.0, 0.5], [1.0, 2.0, np.nan]])
    # window (0, 1): clip below/above, linear in between, round to nearest; NaN -> 0
    assert io.window_image(image, (0.0, 1.0)).tolist() == [[0, 0, 128], [255, 255, 0]]
    assert io.window_image(image, (0.0, 1.0), bits=16).tolist() == [[0, 0, 32768], [65535, 65535, 0]]
    # default window: min..max of the finite values (-1 .. 2)
    assert io.window_image(image).tolist() == [[0, 85, 128], [170, 255, 0]]
    p = tmp_path / "slice.png"
    io.write_png(p, image, (0.0, 1.0))
    assert iio.imread(p).tolist() == [[0, 0, 128], [255, 255, 0]]
    io.write_png(p, image, (0.0, 1.0), bits=16)
    read16 = iio.imread(p)
    assert read16.dtype == np.uint16 and read16.tolist() == [[0, 0, 32768], [65535, 65535, 0]]
    with pytest.raises(ValueError, match="window"):
        io.window_image(image, (1.0, 1.0))


@pytest.mark.parametrize("ext", [".raw", ".h5", ".tif"])
def test_writers_refuse_complex_data_and_missing_grids(tmp_path, ext):
    """Complex volumes were written as their real part (a ComplexWarning only); a None grid or
    geometry raised AttributeError."""
    grid = VolumeGrid(4, 1.0)
    g = circular_geometry([0.0, 1.0], 100.0, 150.0, 1.0, (3, 5))
    volume = np.ones(grid.shape, np.complex64) * (1 + 2j)
    with pytest.raises(ValueError, match=r"^volume: expected real numbers \(float32 is stored\), got dtype complex64$"):
        io.write_volume(tmp_path / f"v{ext}", volume, grid)
    with pytest.raises(ValueError, match="^grid: expected a cbct.VolumeGrid, got NoneType$"):
        io.write_volume(tmp_path / f"v{ext}", volume.real, None)
    with pytest.raises(ValueError, match="^projections: expected real numbers"):
        io.write_projections(tmp_path / f"p{ext}", np.zeros((2, 3, 5), np.complex128), g)
    with pytest.raises(ValueError, match="^geometry: expected a cbct.Geometry, got VolumeGrid$"):
        io.write_projections(tmp_path / f"p{ext}", np.zeros((2, 3, 5), np.float32), grid)
    with pytest.raises(ValueError, match="expected real numbers"), io.volume_writer(tmp_path / f"w{ext}", grid) as writer:
        writer.write(0, volume[:2])
    # a writer left with planes unwritten saves nothing (it used to save them as zeros)
    with pytest.raises(ValueError, match=r"w\.\w+: only 2 of 4 planes were written \(first missing: 1\); nothing was saved"):
        with io.volume_writer(tmp_path / f"w{ext}", grid) as writer:
            writer.write(0, np.ones((1, 4, 4)))
            writer.write(2, np.ones((1, 4, 4)))
    assert sorted(os.listdir(tmp_path)) == []  # nothing written, no temporary left
    io.write_volume(tmp_path / f"v{ext}", np.arange(64).reshape(4, 4, 4) % 3 == 0, grid)  # bools and ints are data
    assert np.array_equal(io.read_volume(tmp_path / f"v{ext}", grid)[0], (np.arange(64).reshape(4, 4, 4) % 3 == 0) * np.float32(1))


def test_unknown_extension_names_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"out\.vtk: unknown extension '\.vtk'"):  # .vtk: .nrrd is a known extension
        io.write_volume(tmp_path / "out.vtk", np.zeros((1, 1, 1)), VolumeGrid(1))


# -- text files ---------------------------------------------------------------------------------
def test_angles_file_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(4)
    angles = rng.uniform(-720, 720, size=17)
    p = tmp_path / "angles.txt"
    io.write_angles(p, angles)
    assert np.array_equal(io.read_angles(p, expected_count=17), angles)
    (tmp_path / "b.txt").write_text("0\n1.5\n\n# comment\n2e1\n")
    assert io.read_angles(tmp_path / "b.txt").tolist() == [0.0, 1.5, 20.0]
    with pytest.raises(ValueError, match=r"b\.txt: found 3 angles, expected 4"):
        io.read_angles(tmp_path / "b.txt", expected_count=4)
    (tmp_path / "c.txt").write_text("0\n1\nninety\n")
    with pytest.raises(ValueError, match=r"c\.txt line 3: expected an angle in degrees, got 'ninety'"):
        io.read_angles(tmp_path / "c.txt")
    (tmp_path / "d.txt").write_text("0 1\n")
    with pytest.raises(ValueError, match=r"d\.txt line 1: expected one angle"):
        io.read_angles(tmp_path / "d.txt")


def test_write_angles_requires_a_1d_array_of_real_angles(tmp_path):
    """A 2-D array was flattened silently (a (n, 2) array wrote 2n 'views')."""
    p = tmp_path / "angles.txt"
    with pytest.raises(ValueError, match=r"^angles_deg: expected a 1-D array \(n_views,\) of angles in degrees, "
                                         r"got shape \(3, 2\)$"):
        io.write_angles(p, np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"got shape \(\)$"):
        io.write_angles(p, 45.0)
    with pytest.raises(ValueError, match=r"^angles_deg: expected real numbers \(angles in degrees\), got dtype <U"):
        io.write_angles(p, ["0", "ninety"])
    with pytest.raises(ValueError, match=r"got dtype complex128"):
        io.write_angles(p, np.array([0, 1j]))
    with pytest.raises(ValueError, match="non-empty array of finite angles"):
        io.write_angles(p, [0.0, np.nan])
    assert not p.exists()
    io.write_angles(p, [0, 90, 180])  # integers are angles too
    assert p.read_text() == "0.0\n90.0\n180.0\n"


def test_pose_and_cone_vec_files(tmp_path):
    rng = np.random.default_rng(5)
    g = _random_geometry(rng, n=6, shape=(7, 9))
    p = tmp_path / "poses.txt"
    io.write_poses(p, g)
    assert io.read_poses(p, (7, 9), expected_count=6) == g
    # ASTRA-style files written by numpy (comma- or space-separated) read back as the same views
    np.savetxt(tmp_path / "vec.txt", g.to_cone_vec(), delimiter=",")
    assert np.allclose(io.read_cone_vec(tmp_path / "vec.txt", (7, 9)).to_cone_vec(), g.to_cone_vec(), rtol=1e-15, atol=0)
    io.write_cone_vec(tmp_path / "vec2.txt", g)
    assert np.array_equal(np.loadtxt(tmp_path / "vec2.txt"), g.to_cone_vec())

    rows = g.to_cone_vec().tolist()
    bad = tmp_path / "bad.txt"
    bad.write_text("# header\n" + "\n".join(" ".join(map(repr, r)) for r in rows[:2]) + "\n1 2 3 4 5 6 7 8 9 10 11\n")
    with pytest.raises(ValueError, match=r"bad\.txt line 4: expected 12 numbers .* got 11"):
        io.read_poses(bad, (7, 9))
    degenerate = np.array(rows)
    degenerate[3, 9:12] = 2.0 * degenerate[3, 6:9]  # v parallel to u
    bad.write_text("\n".join( " ".join(map(repr, r)) for r in degenerate.tolist()) + "\n")
    with pytest.raises(ValueError, match=r"bad\.txt line 4: degenerate pose, detector axes u and v are parallel"):
        io.read_poses(bad, (7, 9))
    on_plane = np.array(rows)
    on_plane[1, 0:3] = on_plane[1, 3:6] + 5 * on_plane[1, 6:9]  # source in the detector plane
    bad.write_text("\n".join( " ".join(map(repr, r)) for r in on_plane.tolist()) + "\n")
    with pytest.raises(ValueError, match=r"bad\.txt line 2: degenerate pose, source lies on the detector plane"):
        io.read_poses(bad, (7, 9))
    with pytest.raises(ValueError, match=r"found 6 views, expected 5"):
        io.read_poses(p, (7, 9), expected_count=5)


# -- the appendix config ------------------------------------------------------------------------
APPENDIX_TEXT = """input file volume: projections.raw
input file angles: raw_AngleN.txt
output file: result.vol
number of projections: 364
voxel size (isotropic): 0.5
isocenter: -127.75
detector element size x (mm): 0.388
detector element size y (mm): 0.776
number of detectors x: 1014
number of detectors y: 374
source to isocenter: 647.7
isocenter to detector: 520.7
volume size: 512
"""


def test_example_config_is_the_appendix_example_verbatim():
    with open(APPENDIX_CFG) as f:
        assert f.read() == APPENDIX_TEXT


def test_appendix_config_interpretation(tmp_path):
    """cbct.config's reading of the appendix keys, checked against the numbers themselves."""
    cfg_path = tmp_path / "appendix.cfg"
    cfg_path.write_text(APPENDIX_TEXT)
    angles = np.arange(364) * (360.0 / 364)
    (tmp_path / "raw_AngleN.txt").write_text("".join(f"{a!r}\n" for a in angles.tolist()))
    cfg = load_config(cfg_path)
    assert cfg.grid.shape == (512, 512, 512) and cfg.grid.voxel_size_mm == (0.5, 0.5, 0.5)
    assert cfg.grid.origin_mm == (-127.75,) * 3
    assert np.allclose(cfg.grid.centre_mm, 0.0)  # -127.75 is the centred grid's corner voxel
    assert cfg.detector_shape == (374, 1014)
    g = cfg.geometry
    beta = np.deg2rad(angles)
    radial = np.stack([np.cos(beta), np.sin(beta), 0 * beta], 1)
    assert np.allclose(g.source, 647.7 * radial, atol=1e-9)
    assert np.allclose(g.detector, -520.7 * radial, atol=1e-9)
    assert np.allclose(g.pixel_pitch_mm, [0.388, 0.776])
    assert np.allclose(g.v, [0, 0, 0.776])
    assert cfg.projections_path == str(tmp_path / "projections.raw")
    assert cfg.output_path == str(tmp_path / "result.vol")
    assert cfg.filter == "ram-lak" and cfg.device is None
    line = cfg.summary()
    assert "364 views" in line and "1014 x 374" in line and "512^3 of 0.5 mm" in line and "\n" not in line


def test_config_accepts_the_package_spelling_isocentre_beside_the_appendix_isocenter(tmp_path):
    angles = np.arange(364) * (360.0 / 364)
    (tmp_path / "raw_AngleN.txt").write_text("".join(f"{a!r}\n" for a in angles.tolist()))
    (tmp_path / "a.cfg").write_text(APPENDIX_TEXT)
    (tmp_path / "b.cfg").write_text(APPENDIX_TEXT.replace("isocenter", "isocentre"))
    a, b = load_config(tmp_path / "a.cfg"), load_config(tmp_path / "b.cfg")
    assert b.grid == a.grid and np.array_equal(b.geometry.source, a.geometry.source)
    assert np.array_equal(b.geometry.detector, a.geometry.detector)
    (tmp_path / "c.cfg").write_text(APPENDIX_TEXT + "isocentre: -127.75\n")  # the same key twice
    with pytest.raises(ValueError, match="isocenter"):
        load_config(tmp_path / "c.cfg")
    from cbct.cli import build_parser

    for spelling in ("--isocentre", "--isocenter"):  # the CLI's spelling, and the config's accepted too
        assert build_parser().parse_args(["phantom", "ball", "b.raw", spelling, "-3.5"]).isocentre == -3.5


def test_config_keys_are_checked_with_suggestions():
    base = APPENDIX_TEXT
    with pytest.raises(ValueError, match=r"line 5: unknown key 'voxel size \(isotropc\)' \(did you mean 'voxel size \(isotropic\)'\?\)"):
        load_config(text=base.replace("voxel size (isotropic)", "voxel size (isotropc)"), geometry=False)
    with pytest.raises(ValueError, match=r"missing required key 'source to isocenter'"):
        load_config(text=base.replace("source to isocenter: 647.7\n", ""), geometry=False)
    with pytest.raises(ValueError, match=r"line 14: 'filter': unknown filter 'hamm'.*did you mean 'hamming'"):
        load_config(text=base + "filter: hamm\n", geometry=False)
    with pytest.raises(ValueError, match=r"line 14: 'volume size' given twice"):
        load_config(text=base + "volume size: 3\n", geometry=False)
    # case and spacing of keys are forgiven; optional keys parse
    values, lines = parse_config("Number  of Projections : 3\nfilter: Shepp_Logan\n")
    assert values == {"number of projections": "3", "filter": "Shepp_Logan"} and lines["filter"] == 2
    cfg = load_config(text=base + "filter: Shepp_Logan\ndevice: cpu\n", geometry=False)
    assert cfg.filter == "shepp-logan" and cfg.device == "cpu"


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("number of projections", "many", "expected a positive integer, got 'many'"),
        ("number of projections", "0", "expected a positive integer, got '0'"),
        ("volume size", "12.5", "expected a positive integer, got '12.5'"),
        ("voxel size (isotropic)", "0", "expected a positive number, got '0'"),
        ("source to isocenter", "-647.7", "expected a positive number, got '-647.7'"),
        ("detector element size x (mm)", "0.388mm", "expected a positive number, got '0.388mm'"),
        ("isocenter", "nan", "expected a finite number, got 'nan'"),
    ],
)
def test_config_values_are_checked(key, value, message):
    lines = APPENDIX_TEXT.splitlines()
    number = next(k for k, line in enumerate(lines, 1) if line.startswith(key + ":"))
    lines[number - 1] = f"{key}: {value}"
    with pytest.raises(ValueError, match=f"line {number}: '{key}'".replace("(", r"\(").replace(")", r"\)") + ": " + message):
        load_config(text="\n".join(lines), geometry=False)


# -- the CLI: bad input -------------------------------------------------------------------------
def _scan_files(folder, n_views=6, shape=(4, 5), size=8, poses=False, extra=""):
    """A small valid scan: config + angles/poses + zero projections, all in ``folder``."""
    nv, nu = shape
    angles = np.arange(n_views) * (360.0 / n_views)
    io.write_angles(folder / "angles.txt", angles)
    g = circular_geometry(np.deg2rad(angles), 100.0, 150.0, (1.0, 1.0), shape)
    io.write_poses(folder / "poses.txt", g)
    io.write_raw(folder / "proj.raw", np.zeros((n_views, nv, nu), np.float32))
    text = (
        "input file volume: proj.raw\n"
        + ("input file geometry: poses.txt\n" if poses else "input file angles: angles.txt\n")
        + "output file: out.raw\n"
        f"number of projections: {n_views}\n"
        "voxel size (isotropic): 1\n"
        f"isocenter: {-(size - 1) / 2}\n"
        "detector element size x (mm): 1\n"
        "detector element size y (mm): 1\n"
        f"number of detectors x: {nu}\n"
        f"number of detectors y: {nv}\n"
        "source to isocenter: 100\n"
        "isocenter to detector: 50\n"
        f"volume size: {size}\n" + extra
    )
    (folder / "scan.cfg").write_text(text)
    return folder / "scan.cfg"


def _replace_line(cfg, key, new_line):
    lines = cfg.read_text().splitlines()
    lines = [new_line if line.startswith(key + ":") else line for line in lines]
    cfg.write_text("\n".join(line for line in lines if line is not None) + "\n")


def _replacing(name, key, new_line, expected):
    """A breaker that replaces the config line of ``key`` by ``new_line``; ``expected``: the message."""
    def breaker(d, cfg):
        _replace_line(cfg, key, new_line)
        return expected

    breaker.__name__ = f"_break_{name}"
    return breaker


_break_missing_key = _replacing("missing_key", "source to isocenter", "# removed",
                                "missing required key 'source to isocenter'")
# ('isocentre to detector' is an accepted spelling of the appendix's key, so misspell otherwise)
_break_misspelled_key = _replacing("misspelled_key", "isocenter to detector", "isocenter to detecter: 50",
                                   "unknown key 'isocenter to detecter' (did you mean 'isocenter to detector'?)")
_break_non_numeric = _replacing("non_numeric", "number of detectors x", "number of detectors x: five",
                                "'number of detectors x': expected a positive integer, got 'five'")
_break_non_positive = _replacing("non_positive", "voxel size (isotropic)", "voxel size (isotropic): -1",
                                 "'voxel size (isotropic)': expected a positive number, got '-1'")
_break_output_folder = _replacing("output_folder", "output file", "output file: no/such/folder/out.raw",
                                  "output folder")
_break_output_is_input = _replacing("output_is_input", "output file", "output file: ./proj.raw", "is also an input file")
_break_output_is_config = _replacing("output_is_config", "output file", "output file: scan.cfg",
                                     "unknown extension '.cfg'")


def _break_projection_size(d, cfg):
    io.write_raw(d / "proj.raw", np.zeros((5, 4, 5), np.float32))  # one view short
    return "'input file volume': proj.raw has 400 bytes, expected 480 (number of projections 6 x detectors y 4 x detectors x 5"


def _break_missing_projections(d, cfg):
    os.remove(d / "proj.raw")
    return "'input file volume': projections file"


def _break_missing_angles(d, cfg):
    os.remove(d / "angles.txt")
    return "'input file angles': file"


def _break_angle_count(d, cfg):
    (d / "angles.txt").write_text("0\n60\n120\n180\n240\n")
    return "angles.txt: found 5 angles, expected 6"


def _break_angle_text(d, cfg):
    (d / "angles.txt").write_text("0\n60\n120\n180 deg\n240\n300\n")
    return "angles.txt line 4: expected one angle in degrees, got '180 deg'"


def _break_pose_columns(d, cfg):
    _replace_line(cfg, "input file angles", "input file geometry: poses.txt")
    lines = (d / "poses.txt").read_text().splitlines()
    lines[4] = " ".join(lines[4].split()[:10])
    (d / "poses.txt").write_text("\n".join(lines) + "\n")
    return "poses.txt line 5: expected 12 numbers (sx sy sz dx dy dz ux uy uz vx vy vz), got 10"


def _break_pose_degenerate(d, cfg):
    _replace_line(cfg, "input file angles", "input file geometry: poses.txt")
    lines = (d / "poses.txt").read_text().splitlines()
    f = lines[3].split()
    lines[3] = " ".join(f[:9] + f[6:9])  # v := u
    (d / "poses.txt").write_text("\n".join(lines) + "\n")
    return "poses.txt line 4: degenerate pose, detector axes u and v are parallel or zero"


def _break_device(d, cfg):
    if _has("resolve_device") and cbct.device.cuda_available():
        pytest.skip("a CUDA device is present")
    cfg.write_text(cfg.read_text() + "device: cuda\n")
    return "no CUDA GPU is available"


BREAKERS = [
    _break_missing_key,
    _break_misspelled_key,
    _break_non_numeric,
    _break_non_positive,
    _break_projection_size,
    _break_missing_projections,
    _break_missing_angles,
    _break_angle_count,
    _break_angle_text,
    _break_pose_columns,
    _break_pose_degenerate,
    _break_output_folder,
    _break_output_is_input,
    _break_output_is_config,
    _break_device,
]


@pytest.mark.parametrize("existing_output", [False, True], ids=["no-output", "old-output"])
@pytest.mark.parametrize("breaker", BREAKERS, ids=lambda f: f.__name__[7:])
def test_backproject_bad_input_fails_cleanly(tmp_path, capsys, breaker, existing_output):
    cfg = _scan_files(tmp_path)
    if existing_output:
        (tmp_path / "out.raw").write_bytes(b"previous good result")
    expected = breaker(tmp_path, cfg)
    before = {f: (tmp_path / f).read_bytes() for f in os.listdir(tmp_path) if (tmp_path / f).is_file()}
    status = main(["backproject", str(cfg)])
    out, err = capsys.readouterr()
    assert status == 2
    assert err.count("\n") == 1 and err.startswith("cbct backproject: error: "), err
    assert expected in err, err
    assert "Traceback" not in err and out == ""
    after = {f: (tmp_path / f).read_bytes() for f in os.listdir(tmp_path) if (tmp_path / f).is_file()}
    assert after == before  # nothing created, nothing modified
    assert not os.path.exists(tmp_path / "no")


def test_bad_config_in_a_subprocess_prints_one_line_and_no_traceback(tmp_path):
    cfg = _scan_files(tmp_path)
    _break_misspelled_key(tmp_path, cfg)
    env = dict(os.environ, PYTHONPATH=PACKAGE_ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("CBCT_DEBUG", None)
    r = subprocess.run([sys.executable, "-m", "cbct", "backproject", str(cfg)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2
    assert r.stdout == ""
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert "did you mean 'isocenter to detector'" in r.stderr
    assert not os.path.exists(tmp_path / "out.raw")


def test_warnings_are_one_line_each_and_radian_angles_get_a_note(tmp_path, capsys):
    """An angles file in radians (a common slip: the appendix's file is in degrees) runs, but
    says so; the FDK short-scan warning is one ``cbct backproject: warning:`` line (it used to
    come twice, each with a Python source line)."""
    cfg = _scan_files(tmp_path)
    io.write_angles(tmp_path / "angles.txt", np.deg2rad(np.arange(6) * 60.0))  # 0 .. 5.236 "degrees"
    assert main(["backproject", str(cfg), "--device", "cpu"]) == 0
    lines = capsys.readouterr().err.splitlines()
    warning = [line for line in lines if ": warning: " in line]
    assert len(warning) == 1 and warning[0].startswith("cbct backproject: warning: views cover 5.2 deg, less than"), lines
    note = [line for line in lines if "note:" in line]
    assert len(note) == 1 and "'input file angles': the angles span only 5.236 deg" in note[0], lines
    assert all(line.startswith("cbct backproject: ") for line in lines), lines  # no source lines
    assert main(["project", str(cfg), "--phantom", "ball", "-o", str(tmp_path / "p.h5"), "--device", "cpu"]) == 0
    assert sum("the angles span only 5.236 deg" in line for line in capsys.readouterr().err.splitlines()) == 1
    io.write_angles(tmp_path / "angles.txt", np.arange(6) * 60.0)  # degrees: no note, no warning
    assert main(["backproject", str(cfg), "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "note:" not in err and ": warning: " not in err, err


def test_help_lists_every_command_and_each_help_runs(capsys):
    """``cbct --help`` summarised ``phantom`` without its ball and ``project`` as taking a
    geometry file (it takes a config file, or --phantom)."""
    from cbct.cli import COMMANDS
    from cbct.commands import phantom

    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert all(name in text for name in COMMANDS)
    assert all(kind.replace("-", " ").lower().split()[0] in COMMANDS["phantom"].lower() for kind in phantom.KINDS)
    assert "phantom" in COMMANDS["project"] and "config" in COMMANDS["project"] and "geometry file" not in COMMANDS["project"]
    for name in COMMANDS:
        with pytest.raises(SystemExit) as info:
            main([name, "--help"])
        assert info.value.code == 0 and f"usage: cbct {name}" in capsys.readouterr().out


def test_project_bad_input_fails_cleanly(tmp_path, capsys):
    cfg = _scan_files(tmp_path)
    grid = VolumeGrid(8, 1.0)
    io.write_raw(tmp_path / "vol.raw", np.zeros((7, 8, 8), np.float32))  # wrong size
    before = (tmp_path / "proj.raw").read_bytes()
    assert main(["project", str(cfg), str(tmp_path / "vol.raw")]) == 2
    err = capsys.readouterr().err
    assert "vol.raw: file has 1792 bytes, expected 2048" in err and err.count("\n") == 1
    assert (tmp_path / "proj.raw").read_bytes() == before
    io.write_raw(tmp_path / "vol.raw", np.zeros(grid.shape, np.float32))
    assert main(["project", str(cfg), str(tmp_path / "vol.raw"), "-o", str(tmp_path / "vol.raw")]) == 2
    assert "is also an input file" in capsys.readouterr().err
    assert main(["project", str(cfg), str(tmp_path / "nothing.raw")]) == 2
    assert "nothing.raw: file does not exist" in capsys.readouterr().err
    assert main(["project", str(cfg), str(tmp_path / "vol.raw"), "--steps", "centres"]) == 2
    err = capsys.readouterr().err
    assert "--steps: expected an integer or voxel-centres, got 'centres'" in err and err.count("\n") == 1, err
    assert main(["project", str(cfg), str(tmp_path / "vol.raw"), "--steps", "voxel-centres"]) == 2
    assert "--steps: voxel-centres is a rule of --method joseph" in capsys.readouterr().err
    _no_temp_files(tmp_path)


def test_project_on_voxel_centre_planes(tmp_path):
    """``cbct project --method joseph --steps voxel-centres`` writes what the API computes."""
    cfg = _scan_files(tmp_path)
    grid = VolumeGrid(8, 1.0)
    volume = np.random.default_rng(4).random(grid.shape).astype(np.float32)
    io.write_raw(tmp_path / "vol.raw", volume)
    out = tmp_path / "p.raw"
    assert main(["project", str(cfg), str(tmp_path / "vol.raw"), "-o", str(out), "--method", "joseph", "--steps",
                 "voxel-centres", "--device", "cpu", "-q"]) == 0
    from cbct.config import load_config

    config = load_config(cfg)
    expected = cbct.forward_project(volume, config.geometry, config.grid, method="joseph", n_steps="voxel-centres",
                                    device="cpu")
    got = io.read_raw(out, expected.shape)
    assert np.abs(expected).max() > 0
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6 * np.abs(expected).max())


# -- progress bar -------------------------------------------------------------------------------
class _Stream:
    def __init__(self, tty):
        self.tty, self.text = tty, ""

    def isatty(self):
        return self.tty

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_progress_bar_terminal_log_and_quiet_modes():
    from cbct.progress import ProgressBar

    tty = _Stream(True)
    with ProgressBar("fdk", stream=tty, min_interval_s=0.0, width=10) as bar:
        for k in range(1, 5):
            bar(k, 4)
    frames = tty.text.split("\r")[1:]
    assert frames[0].startswith("fdk [##........]  25%  1/4")  # 2.5 of 10 cells rounds to 2
    assert frames[-1].startswith("fdk [##########] 100%  4/4") and tty.text.endswith("\n")
    assert tty.text.count("\n") == 1

    log = _Stream(False)
    with ProgressBar("fdk", stream=log) as bar:
        for k in range(1, 5):
            bar(k, 4)
    assert log.text.count("\n") == 1 and log.text.startswith("fdk: 4/4 in ")

    quiet = _Stream(True)
    with ProgressBar("fdk", stream=quiet, enabled=False) as bar:
        bar(1, 1)
    assert quiet.text == ""


def test_progress_stages_count_views_once_and_plain_callbacks_keep_two_arguments():
    """`cbct backproject` showed 728/728 for 364 views: filtering and backprojection both counted."""
    from cbct.progress import ProgressBar
    from cbct.streaming import fdk_streaming, forward_project_streaming

    n = 12
    g = circular_geometry(np.linspace(0, 2 * np.pi, n, endpoint=False), 100.0, 150.0, 1.0, (6, 8))
    grid = VolumeGrid((64, 16, 16), 0.5)
    p = np.ones((n, 6, 8), np.float32)
    plain = []
    fdk_streaming(p, g, grid, out=lambda z, s: None, device="cpu", progress=lambda d, t: plain.append((d, t)))
    assert plain[-1] == (2 * n, 2 * n)  # the work: n filtered, n backprojected into one slab

    class Staged:
        takes_stage = True

        def __init__(self):
            self.calls = []

        def __call__(self, done, total, stage=None):
            self.calls.append((done, total, stage))

    # 64 planes in slabs of 32 (the CPU alignment): every view is backprojected twice
    staged, stats = Staged(), {}
    fdk_streaming(p, g, grid, memory_bytes=320_000, out=lambda z, s: None, device="cpu", progress=staged, stats=stats)
    assert len(stats["plan"]["slabs"]) == 2
    stages = [c[2] for c in staged.calls]
    assert staged.calls[-1][:2] == (3 * n, 3 * n)
    assert stages[0].startswith("filtered ") and f"filtered {n}/{n} views" in stages
    assert stages[-1] == f"backprojected {n}/{n} views into slab 2/2"
    assert all(int(t.split()[1].split("/")[1]) == n for t in stages)  # counts of views, never of work items

    staged = Staged()
    forward_project_streaming(np.ones(grid.shape, np.float32), g, grid, out=lambda a, c: None, device="cpu",
                              progress=staged)
    assert staged.calls[-1] == (n, n, f"projected {n}/{n} views")

    log = _Stream(False)
    with ProgressBar("cbct backproject", stream=log) as bar:
        fdk_streaming(p, g, grid, out=lambda z, s: None, device="cpu", progress=bar)
    assert log.text.startswith(f"cbct backproject: backprojected {n}/{n} views in ") and log.text.count("\n") == 1
    tty = _Stream(True)
    with ProgressBar("fdk", stream=tty, min_interval_s=0.0, width=10) as bar:
        bar(3, 24, stage="filtered 3/12 views")
    assert tty.text.startswith("\rfdk [#.........]  12%  filtered 3/12 views  ")


def test_backproject_progress_line_counts_views(tmp_path, capsys):
    cfg = _scan_files(tmp_path, n_views=10, extra="device: cpu\n")
    assert main(["backproject", str(cfg)]) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if " in " in line and "views" in line]
    assert len(lines) == 1 and lines[0].startswith("cbct backproject: backprojected 10/10 views in "), lines


# -- end to end (need cbct.fdk, cbct.forward_project and the phantoms package) -------------------
def _fov_mask(geometry, grid, margin_px=2.0):
    """Voxels whose centres project inside every view's detector (with a margin), in numpy."""
    z, y, x = np.meshgrid(*[o + s * np.arange(n) for o, s, n in zip(grid.origin_mm[::-1], grid.voxel_size_mm[::-1], grid.shape)], indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), z.ravel(), np.ones(x.size)], axis=0)
    inside = np.ones(x.size, dtype=bool)
    nv, nu = geometry.shape
    for P in geometry.to_matrices():  # loop over views
        h = P @ pts
        i, j = h[0] / h[2], h[1] / h[2]
        inside &= (i >= margin_px) & (i <= nu - 1 - margin_px) & (j >= margin_px) & (j <= nv - 1 - margin_px)
    return inside.reshape(grid.shape)


def _imagej_import_raw(path, width, height, images):
    """What ImageJ's File > Import > Raw does with 32-bit Real, offset 0, no gap, little-endian."""
    with open(path, "rb") as f:
        data = f.read()
    assert len(data) == width * height * images * 4
    return np.frombuffer(data, dtype="<f4").reshape(images, height, width)


def _small_scan(folder, *, size=48, voxel=1.0, n_views=180, nu=96, nv=80, extra=""):
    angles = np.arange(n_views) * (360.0 / n_views)
    io.write_angles(folder / "angles.txt", angles)
    (folder / "scan.cfg").write_text(
        "input file volume: proj.raw\n"
        "input file angles: angles.txt\n"
        "output file: recon.raw\n"
        f"number of projections: {n_views}\n"
        f"voxel size (isotropic): {voxel}\n"
        f"isocenter: {-(size - 1) / 2 * voxel}\n"
        "detector element size x (mm): 1.0\n"
        "detector element size y (mm): 1.0\n"
        f"number of detectors x: {nu}\n"
        f"number of detectors y: {nv}\n"
        "source to isocenter: 200\n"
        "isocenter to detector: 100\n"
        f"volume size: {size}\n" + extra
    )
    return folder / "scan.cfg"


@needs_fdk
@needs_projector
@needs_phantoms
def test_phantom_project_backproject_end_to_end(tmp_path, capsys):
    cfg = _small_scan(tmp_path, extra="device: cpu\n")
    assert main(["phantom", "shepp-logan", str(tmp_path / "phantom.h5"), "--config", str(cfg), "--density", "0.02"]) == 0
    assert main(["project", str(cfg), str(tmp_path / "phantom.h5")]) == 0
    assert main(["backproject", str(cfg)]) == 0
    err = capsys.readouterr().err
    summary = [line for line in err.splitlines() if line.startswith("cbct backproject: 180 views")]
    assert len(summary) == 1 and "96 x 80" in summary[0] and "48^3 of 1 mm" in summary[0]

    truth, grid = io.read_volume(tmp_path / "phantom.h5")
    config = load_config(cfg)
    assert grid == config.grid
    recon = _imagej_import_raw(tmp_path / "recon.raw", 48, 48, 48)
    mask = _fov_mask(config.geometry, grid)
    assert mask.sum() > 0.5 * mask.size
    r = np.corrcoef(recon[mask], truth[mask])[0, 1]
    assert r >= 0.99, r
    # ImageJ's width is world x: the skull (semi-axes 0.69 and 0.92 of 24 mm in x and y) spans
    # about 33 columns and 44 rows of the centre image
    image = recon[24] > 0.01
    columns, rows = np.flatnonzero(image.any(axis=0)), np.flatnonzero(image.any(axis=1))
    assert abs(np.ptp(columns) + 1 - 0.69 * 48) <= 2 and abs(np.ptp(rows) + 1 - 0.92 * 48) <= 2
    # quantitative: the brain region (0.02 * (1 - 0.8): skull minus the -0.8 ellipsoid) within 3 %
    inner = np.isclose(truth, 0.02 * 0.2, rtol=0, atol=1e-6)
    assert inner.sum() > 10000
    assert abs(np.median(recon[inner & mask]) / (0.02 * 0.2) - 1) < 0.03


@needs_fdk
@needs_phantoms
def test_exact_projections_and_quiet_h5_and_tiff_outputs(tmp_path, capsys):
    """--phantom ball exact line integrals -> .h5 projections -> backproject to .h5 and .tif."""
    cfg = _small_scan(tmp_path, size=32, voxel=1.5, n_views=90, nu=80, nv=64)
    text = cfg.read_text().replace("proj.raw", "proj.h5").replace("recon.raw", "recon.h5")
    cfg.write_text(text)
    assert main(["project", str(cfg), "--phantom", "ball", "--radius", "15", "--density", "0.02", "-q"]) == 0
    proj, geom = io.read_projections(tmp_path / "proj.h5")
    assert geom == load_config(cfg).geometry
    # the chord through the centre of a ball of radius R is 2R: the central pixel sees 2 * 15 mm * 0.02
    # (96 even columns: the centre lies between pixels, so check the maximum against the analytic chord
    # of the nearest pixel ray, which passes within half a pixel/magnification of the centre)
    assert abs(proj.max() / (2 * 15 * 0.02) - 1) < 2e-3
    assert main(["backproject", str(cfg), "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # --quiet: nothing on stderr
    vol, grid = io.read_volume(tmp_path / "recon.h5")
    assert grid == load_config(cfg).grid
    prov = io.provenance_h5(tmp_path / "recon.h5")
    assert prov["command"] == "cbct backproject" and prov["config_text"] == text
    centre = vol[8:24, 8:24, 8:24]
    z, y, x = np.meshgrid(*(np.arange(8, 24) - 15.5,) * 3, indexing="ij")
    interior = centre[(x**2 + y**2 + z**2) * 1.5**2 < 10.0**2]
    assert abs(interior.mean() / 0.02 - 1) < 0.01
    cfg.write_text(text.replace("recon.h5", "recon.tif"))
    assert main(["backproject", str(cfg), "-q"]) == 0
    vol_tif, grid_tif = io.read_volume(tmp_path / "recon.tif")
    assert grid_tif == grid and np.array_equal(vol_tif, vol)


@needs_fdk
@needs_phantoms
def test_appendix_example_at_reduced_volume_size(tmp_path, capsys):
    """examples/appendix.cfg with its projection geometry (364 views of 1014 x 374, 0.388 x 0.776 mm,
    SID 647.7, ISO-detector 520.7) as written; only the three volume keys shrink the volume."""
    with open(APPENDIX_CFG) as f:
        text = f.read()
    small = (
        text.replace("voxel size (isotropic): 0.5", "voxel size (isotropic): 4")
        .replace("isocenter: -127.75", "isocenter: -62")
        .replace("volume size: 512", "volume size: 32")
    )
    assert sum(a != b for a, b in zip(text.splitlines(), small.splitlines())) == 3
    cfg = tmp_path / "appendix.cfg"
    cfg.write_text(small)
    angles = np.arange(364) * (360.0 / 364)
    (tmp_path / "raw_AngleN.txt").write_text("".join(f"{a!r}\n" for a in angles.tolist()))
    assert main(["project", str(cfg), "--phantom", "ball", "--radius", "50", "--density", "0.02", "-q"]) == 0
    assert os.path.getsize(tmp_path / "projections.raw") == 364 * 374 * 1014 * 4
    assert main(["backproject", str(cfg)]) == 0
    err = capsys.readouterr().err
    assert "364 views" in err and "1014 x 374 of 0.388 x 0.776 mm" in err
    vol = _imagej_import_raw(tmp_path / "result.vol", 32, 32, 32)
    z, y, x = np.meshgrid(*(np.arange(32) - 15.5,) * 3, indexing="ij")
    r = 4.0 * np.sqrt(x**2 + y**2 + z**2)
    assert abs(vol[r < 40].mean() / 0.02 - 1) < 0.01
    assert abs(vol[(r > 60) & (r < 80)]).max() < 0.1 * 0.02
    os.remove(tmp_path / "projections.raw")  # 552 MB: do not keep it in pytest's kept tmp folders


def test_pose_file_config_matches_the_angles_config(tmp_path):
    cfg = _scan_files(tmp_path)
    by_angles = load_config(cfg)
    text = cfg.read_text().replace("input file angles: angles.txt", "input file geometry: poses.txt")
    by_poses = load_config(text=text, base_dir=str(tmp_path))
    assert by_poses.geometry == by_angles.geometry  # write_poses writes exact float text
    assert by_poses.grid == by_angles.grid and by_poses.angles_path is None
    assert "6 views from poses poses.txt" in by_poses.summary()
    # with poses, the distance and pixel keys are optional, but checked when given
    lean = "\n".join(
        line for line in text.splitlines()
        if not line.startswith(("source to", "isocenter to", "detector element"))
    )
    assert load_config(text=lean, base_dir=str(tmp_path)).geometry == by_angles.geometry
    with pytest.raises(ValueError, match=r"line 12: 'isocenter to detector': 80 mm disagrees with the pose file \(median 50 mm\)"):
        load_config(text=text.replace("isocenter to detector: 50", "isocenter to detector: 80"), base_dir=str(tmp_path))
    with pytest.raises(ValueError, match=r"'detector element size x \(mm\)': 1.1 mm disagrees with the pose file"):
        load_config(text=text.replace("detector element size x (mm): 1", "detector element size x (mm): 1.1"), base_dir=str(tmp_path))
    with pytest.raises(ValueError, match=r"give either 'input file angles' or 'input file geometry'"):
        load_config(text=text + "input file angles: angles.txt\n", base_dir=str(tmp_path))


@needs_phantoms
def test_phantom_command_writes_the_phantoms_volumes(tmp_path, capsys):
    import phantoms

    # sine bar on its own fitted grid, HDF5 with the measurement layout
    assert main(["phantom", "sine", str(tmp_path / "sine.h5"), "--frequencies", "0.5,1", "-q"]) == 0
    vol, grid = io.read_volume(tmp_path / "sine.h5")
    ref = phantoms.sine_phantom(None, (0.5, 1.0))
    assert grid == ref.grid and np.array_equal(vol, ref.volume)
    layout = json.loads(io.provenance_h5(tmp_path / "sine.h5")["sine_layout"])
    assert layout["regions"] == [list(r) for r in ref.layout.regions]
    assert layout["z_index"] == ref.layout.z_index and layout["y_index"] == ref.layout.y_index
    # Shepp-Logan on a config's grid, as raw: the same voxels as phantoms.shepp_logan_3d itself
    cfg = _scan_files(tmp_path, size=16)
    assert main(["phantom", "shepp-logan", str(tmp_path / "sl.raw"), "--config", str(cfg), "-q"]) == 0
    grid = load_config(cfg, geometry=False).grid
    expected = phantoms.shepp_logan_3d(fov_mm=16.0).voxelize(grid, supersample=3)
    assert np.array_equal(io.read_raw(tmp_path / "sl.raw", grid.shape), expected)
    # option errors are one line, nothing written
    assert main(["phantom", "ball", str(tmp_path / "b.raw"), "--config", str(cfg), "--size", "8"]) == 2
    assert "give either --config or --size" in capsys.readouterr().err
    assert main(["phantom", "ball", str(tmp_path / "b.raw"), "--radius", "-2"]) == 2
    assert "--radius: expected a positive number" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "b.raw")
    # sine with --size: 0.25 mm voxels as --help says (they were 1 mm, whose Nyquist limit 0.5 lp/mm refused 1.5)
    assert main(["phantom", "sine", str(tmp_path / "s2.h5"), "--size", "80", "--frequencies", "1.5", "-q"]) == 0
    vol, grid = io.read_volume(tmp_path / "s2.h5")
    assert grid == VolumeGrid(80, 0.25)
    layout = json.loads(io.provenance_h5(tmp_path / "s2.h5")["sine_layout"])
    a, b = layout["regions"][0]
    row = vol[layout["z_index"], layout["y_index"], a:b] - vol[layout["z_index"], layout["y_index"], a:b].mean()
    assert len(row) == 8  # 3 periods of 1.5 lp/mm on 0.25 mm voxels: the spectrum's peak is exactly that bin
    assert np.fft.rfftfreq(len(row), 0.25)[np.argmax(np.abs(np.fft.rfft(row)))] == 1.5  # lp/mm
    assert main(["phantom", "sine", str(tmp_path / "s3.h5"), "--size", "40", "--frequencies", "1.5"]) == 2
    assert "--size: 40 voxels along x are too few for the sine pattern" in capsys.readouterr().err
    assert main(["phantom", "sine", str(tmp_path / "s3.h5"), "--frequencies", "0,1"]) == 2
    assert capsys.readouterr().err.startswith("cbct phantom: error: --frequencies: expected a non-empty list of positive")
    assert not os.path.exists(tmp_path / "s3.h5")


@pytest.mark.parametrize("ext", [".h5", ".tif"])
def test_projection_files_with_stored_geometry_are_checked_against_the_config(tmp_path, ext):
    from cbct.config import check_backproject_files

    cfg_path = _scan_files(tmp_path)
    cfg_path.write_text(cfg_path.read_text().replace("proj.raw", "proj" + ext))
    cfg = load_config(cfg_path)
    proj = np.zeros((6, 4, 5), np.float32)
    io.write_projections(tmp_path / ("proj" + ext), proj, cfg.geometry)
    assert check_backproject_files(cfg) == []
    moved = cfg.geometry.transformed(translation=(0.0, 0.0, 0.5))  # e.g. simulated with actual robot poses
    io.write_projections(tmp_path / ("proj" + ext), proj, moved)
    (note,) = check_backproject_files(cfg)
    assert "differs from the config's by up to 0.5 mm" in note
    io.write_projections(tmp_path / ("proj" + ext), proj[:5], cfg.geometry[:5])
    with pytest.raises(ValueError, match=r"line 1: 'input file volume': proj\.(h5|tif) holds projections of shape \(5, 4, 5\), expected \(6, 4, 5\)"):
        check_backproject_files(cfg)


def test_backproject_iterative_algorithms_from_the_config(tmp_path, capsys):
    """'algorithm: sirt' / 'cgls' give what cbct.sirt / cbct.cgls give on the same data, with the
    residuals recorded; the keys that do not fit the algorithm are one-line errors."""
    from cbct.iterative import cgls, sirt

    rng = np.random.default_rng(3)
    cfg = _small_scan(tmp_path, size=12, n_views=20, nu=20, nv=16, extra="device: cpu\nalgorithm: sirt\niterations: 7\n")
    config = load_config(cfg)
    assert (config.algorithm, config.iterations, config.nonnegative) == ("sirt", 7, True)
    truth = rng.uniform(0.0, 0.02, size=config.grid.shape).astype(np.float32)
    from cbct.projectors import forward_project

    projections = forward_project(truth, config.geometry, config.grid, device="cpu")
    io.write_raw(tmp_path / "proj.raw", projections)
    assert main(["backproject", str(cfg), "--quiet"]) == 0
    expected, residuals = sirt(projections, config.geometry, config.grid, iterations=7, lower=0.0, device="cpu")
    np.testing.assert_array_equal(_imagej_import_raw(tmp_path / "recon.raw", 12, 12, 12), expected)
    recorded = json.loads(json.loads((tmp_path / "recon.raw.json").read_text())["provenance"]["residual_norms"])
    assert recorded == pytest.approx(list(residuals), rel=1e-12)
    assert residuals[-1] < 0.5 * residuals[0]
    # ordered subsets
    plain = cfg.read_text()
    cfg.write_text(plain + "subsets: 5\n")
    assert main(["backproject", str(cfg)]) == 0
    assert "SIRT, 7 iterations, x >= 0, 5 subsets" in capsys.readouterr().err
    expected_os, _ = sirt(projections, config.geometry, config.grid, iterations=7, lower=0.0, subsets=5, device="cpu")
    np.testing.assert_array_equal(_imagej_import_raw(tmp_path / "recon.raw", 12, 12, 12), expected_os)
    last = len(plain.splitlines()) + 1
    for line, message in (("subsets: 21", f"line {last}: 'subsets': expected at most the number of projections (20), got 21"),
                          ("subsets: 0", f"line {last}: 'subsets': expected a positive integer")):
        cfg.write_text(plain + line + "\n")
        assert main(["backproject", str(cfg)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    cfg.write_text(plain)
    _replace_line(cfg, "algorithm", "algorithm: CGLS")
    _replace_line(cfg, "iterations", "iterations: 4")
    assert main(["backproject", str(cfg)]) == 0
    assert "CGLS, 4 iterations" in capsys.readouterr().err
    expected, _ = cgls(projections, config.geometry, config.grid, iterations=4, device="cpu")
    np.testing.assert_array_equal(_imagej_import_raw(tmp_path / "recon.raw", 12, 12, 12), expected)
    # the trilinear pair
    text = cfg.read_text()
    cfg.write_text(text + "projector: Joseph\n")
    assert main(["backproject", str(cfg)]) == 0
    assert "CGLS, 4 iterations, joseph projector" in capsys.readouterr().err
    joseph, _ = cgls(projections, config.geometry, config.grid, iterations=4, projector="joseph", device="cpu")
    np.testing.assert_array_equal(_imagej_import_raw(tmp_path / "recon.raw", 12, 12, 12), joseph)
    assert not np.array_equal(joseph, expected)
    # total variation: needs its weight, which only it takes
    cfg.write_text(text.replace("algorithm: CGLS", "algorithm: fista-tv") + "tv weight: 0.02\n")
    assert main(["backproject", str(cfg)]) == 0
    assert "FISTA-TV, 4 iterations, x >= 0, TV weight 0.02" in capsys.readouterr().err
    from cbct.iterative import fista_tv

    tv, _ = fista_tv(projections, config.geometry, config.grid, tv_weight=0.02, iterations=4, lower=0.0, device="cpu")
    np.testing.assert_array_equal(_imagej_import_raw(tmp_path / "recon.raw", 12, 12, 12), tv)
    for body, message in ((text.replace("algorithm: CGLS", "algorithm: fista-tv"), "'algorithm: fista-tv' needs a 'tv weight:' line"),
                          (text + "tv weight: 0.02\n", "'tv weight': only for 'algorithm: fista-tv'"),
                          (text.replace("algorithm: CGLS", "algorithm: fista-tv") + "tv weight: -1\n", "expected a positive number")):
        cfg.write_text(body)
        assert main(["backproject", str(cfg)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    cfg.write_text(text + "projector: josef\n")
    assert main(["backproject", str(cfg)]) == 2
    assert "unknown projector 'josef', expected one of siddon, joseph" in capsys.readouterr().err
    cfg.write_text(text)
    for key, line, message in (("algorithm", "algorithm: art", "unknown algorithm 'art'"),
                               ("iterations", "iterations: 0", "positive integer"),
                               ("iterations", "filter: hann", "only for 'algorithm: fdk'"),
                               ("iterations", "nonnegative: yes", "only for 'algorithm: sirt'"),
                               ("iterations", "subsets: 2", "only for 'algorithm: sirt' (CGLS uses every view"),
                               ("algorithm", "nonnegative: maybe", "expected yes or no")):
        text = cfg.read_text()
        _replace_line(cfg, key, line)
        assert main(["backproject", str(cfg)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
        cfg.write_text(text)
    _replace_line(cfg, "algorithm", "device: cpu")  # back to FDK: iterations is not for it
    text = cfg.read_text().replace("device: cpu\ndevice: cpu\n", "device: cpu\n")
    cfg.write_text(text)
    assert main(["backproject", str(cfg)]) == 2
    assert "only for the iterative algorithms (sirt, cgls, fista-tv" in capsys.readouterr().err
    _replace_line(cfg, "iterations", "algorithm: sirt")
    assert main(["backproject", str(cfg), "--memory", "64KB"]) == 2
    assert "keeps the whole projection stack" in capsys.readouterr().err


def test_project_step_mm_option(tmp_path, capsys):
    """cbct project --method raymarch --step-mm gives forward_project(..., step_mm=) bit for bit;
    misuse is a one-line error."""
    cfg = _small_scan(tmp_path, size=12, n_views=6, nu=16, nv=12, extra="device: cpu\n")
    config = load_config(cfg)
    rng = np.random.default_rng(0)
    volume = rng.uniform(0, 0.02, config.grid.shape).astype(np.float32)
    io.write_volume(tmp_path / "vol.h5", volume, config.grid)
    assert main(["project", str(cfg), str(tmp_path / "vol.h5"), "--method", "raymarch", "--step-mm", "0.4",
                 "-o", str(tmp_path / "p.h5"), "--quiet"]) == 0
    from cbct.projectors import forward_project

    expected = forward_project(volume, config.geometry, config.grid, method="raymarch", step_mm=0.4, device="cpu")
    np.testing.assert_array_equal(io.read_projections(tmp_path / "p.h5")[0], expected)
    # --method joseph: plane copies built from slabs, the same numbers as the Python call, with
    # and without a budget (one that holds the copies)
    expected = forward_project(volume, config.geometry, config.grid, method="joseph", n_steps=30, device="cpu")
    for budget in ([], ["--memory", "1MB"]):
        assert main(["project", str(cfg), str(tmp_path / "vol.h5"), "--method", "joseph", "--steps", "30",
                     "-o", str(tmp_path / "j.h5"), "--quiet", *budget]) == 0
        np.testing.assert_array_equal(io.read_projections(tmp_path / "j.h5")[0], expected)
    assert main(["project", str(cfg), str(tmp_path / "vol.h5"), "--method", "joseph", "--steps", "30", "--sampler",
                 "half", "-o", str(tmp_path / "h.h5"), "--quiet", "--memory", "1MB"]) == 0
    half = forward_project(volume, config.geometry, config.grid, method="joseph", n_steps=30, device="cpu", sampler="half")
    np.testing.assert_array_equal(io.read_projections(tmp_path / "h.h5")[0], half)
    assert not np.array_equal(half, expected)
    for extra, message in ((["--step-mm", "0"], "--step-mm: expected a positive"),
                           (["--step-mm", "0.4"], "only used with --method raymarch"),
                           (["--method", "raymarch", "--steps", "9", "--step-mm", "0.4"], "not with --steps"),
                           (["--steps", "9"], "--steps: only used with --method raymarch or joseph"),
                           (["--method", "joseph", "--memory", "280KB"], "too small: method='joseph' (its plane copies"),
                           (["--method", "raymarch", "--sampler", "half"], "--sampler: only used with --method joseph")):
        assert main(["project", str(cfg), str(tmp_path / "vol.h5"), "-o", str(tmp_path / "q.h5"), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
