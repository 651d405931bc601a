"""Scanner input (cbct.scanner_files, the preprocessing config keys): TIFF/PNG folders and globs
in natural order, BigTIFF stacks, DXchange HDF5, counts with flat/dark fields through
`cbct backproject`, and the one-line refusals of bad input."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

import phantoms
from cbct import circular_geometry
from cbct.cli import main
from cbct.preprocess import to_counts
from cbct.scanner_files import open_scan_reader, series_files

tifffile = pytest.importorskip("tifffile")

N_VIEWS, NV, NU = 12, 10, 14
ANGLES = np.linspace(0, 360, N_VIEWS, endpoint=False)


@pytest.fixture(scope="module")
def acquisition():
    geometry = circular_geometry(np.deg2rad(ANGLES), 100.0, 160.0, (1.0, 1.0), (NV, NU))
    p = np.asarray(phantoms.ball(3.0, 0.1).line_integrals(geometry, device="cpu"), dtype=np.float64)
    rng = np.random.default_rng(0)
    dark = 200.0 + 10 * rng.random((NV, NU))
    flat = dark + 3e4 * (0.9 + 0.2 * rng.random((NV, NU)))
    counts = np.round(to_counts(p, flat, dark)).astype(np.uint16)
    return geometry, p, flat, dark, counts


def _tiff_folder(folder, counts, name="proj_{}.tif"):
    os.makedirs(folder, exist_ok=True)
    for k, image in enumerate(counts):
        tifffile.imwrite(os.path.join(folder, name.format(k)), image)


def test_folder_and_glob_in_natural_order(tmp_path, acquisition):
    counts = acquisition[4]
    _tiff_folder(tmp_path / "views", counts)
    files = series_files(str(tmp_path / "views"))
    assert [os.path.basename(f) for f in files[:3] + files[-1:]] == ["proj_0.tif", "proj_1.tif", "proj_2.tif", "proj_11.tif"]
    with open_scan_reader(str(tmp_path / "views" / "proj_*.tif"), (N_VIEWS, NV, NU)) as reader:
        np.testing.assert_array_equal(reader.read(9, 12), counts[9:12])
    # PNG (16-bit) reads the same numbers
    import imageio.v3 as iio

    os.makedirs(tmp_path / "png")
    for k, image in enumerate(counts[:3]):
        iio.imwrite(tmp_path / "png" / f"v{k:03d}.png", image)
    with open_scan_reader(str(tmp_path / "png")) as reader:
        np.testing.assert_array_equal(reader.read(0, 3), counts[:3])


def test_bigtiff_and_dxchange(tmp_path, acquisition):
    counts = acquisition[4]
    path = tmp_path / "stack.tif"
    tifffile.imwrite(path, counts.astype(np.float32), bigtiff=True)
    with open(path, "rb") as f:
        assert f.read(4) == b"II\x2b\x00"  # a BigTIFF header
    with open_scan_reader(str(path)) as reader:
        assert reader.shape == counts.shape
        np.testing.assert_array_equal(reader.read(3, 5), counts[3:5])
    dx = tmp_path / "scan.h5"
    with h5py.File(dx, "w") as f:
        f["exchange/data"] = counts
    with open_scan_reader(str(dx)) as reader:
        np.testing.assert_array_equal(reader.read(0, 2), counts[:2])


def _config(folder, projections, extra=""):
    text = f"""input file volume: {projections}
input file angles: angles.txt
output file: out.h5
number of projections: {N_VIEWS}
voxel size (isotropic): 1
isocenter: -7.5
detector element size x (mm): 1
detector element size y (mm): 1
number of detectors x: {NU}
number of detectors y: {NV}
source to isocenter: 100
isocenter to detector: 60
volume size: 16
device: cpu
{extra}"""
    np.savetxt(folder / "angles.txt", ANGLES)
    (folder / "scan.cfg").write_text(text)
    return str(folder / "scan.cfg")


def _reference(tmp_path, p):
    """The same config on the exact line integrals (raw)."""
    ref = tmp_path / "ref"
    ref.mkdir()
    p.astype("<f4").tofile(ref / "p.raw")
    assert main(["backproject", _config(ref, "p.raw"), "--quiet"]) == 0
    with h5py.File(ref / "out.h5") as f:
        return f["volume"][()]


def test_backproject_counts_from_a_tiff_folder(tmp_path, acquisition, capsys):
    geometry, p, flat, dark, counts = acquisition
    expected = _reference(tmp_path, p)
    _tiff_folder(tmp_path / "views", counts)
    tifffile.imwrite(tmp_path / "flat.tif", np.stack([flat, flat]).astype(np.float32))  # two frames, averaged
    tifffile.imwrite(tmp_path / "dark.tif", dark.astype(np.float32))
    cfg = _config(tmp_path, "views/proj_*.tif", "input file flat: flat.tif\ninput file dark: dark.tif\n")
    assert main(["backproject", cfg]) == 0
    err = capsys.readouterr().err
    assert "0 non-positive I - dark value(s) clipped" in err
    with h5py.File(tmp_path / "out.h5") as f:
        got = f["volume"][()]
    # counts rounded to integers: line integrals within ~1/(2 * 3e4 e^-p) of the truth
    assert np.abs(got - expected).max() < 2e-3 * np.abs(expected).max()
    # DXchange: data, data_white, data_dark from one file
    with h5py.File(tmp_path / "scan.h5", "w") as f:
        f["exchange/data"] = counts
        f["exchange/data_white"] = np.stack([flat] * 3)
        f["exchange/data_dark"] = dark[None]
        f["exchange/theta"] = ANGLES
    os.remove(tmp_path / "out.h5")
    assert main(["backproject", _config(tmp_path, "scan.h5"), "--quiet"]) == 0
    with h5py.File(tmp_path / "out.h5") as f:
        np.testing.assert_allclose(f["volume"][()], got, atol=1e-5)


def test_backproject_with_crop_and_binning(tmp_path, acquisition):
    geometry, p, flat, dark, counts = acquisition
    from cbct import fdk
    from cbct.geometry import VolumeGrid
    from cbct.preprocess import bin_detector, crop_detector

    tifffile.imwrite(tmp_path / "counts.tif", counts.astype(np.float32))
    tifffile.imwrite(tmp_path / "flat.tif", flat.astype(np.float32))
    tifffile.imwrite(tmp_path / "dark.tif", dark.astype(np.float32))
    cfg = _config(tmp_path, "counts.tif", "input file flat: flat.tif\ninput file dark: dark.tif\n"
                                          "detector crop: 1 9 0 14\ndetector binning: 2\n")
    assert main(["backproject", cfg, "--quiet"]) == 0
    q, g = bin_detector(*crop_detector(p, geometry, (1, 9, 0, 14)), 2)
    want = fdk(q, g, VolumeGrid((16, 16, 16), 1.0, (-7.5,) * 3), device="cpu")
    with h5py.File(tmp_path / "out.h5") as f:
        got = f["volume"][()]
    assert np.abs(got - want).max() < 2e-3 * np.abs(want).max()


@pytest.mark.parametrize("case, message", [
    ("missing", "number 5 is missing between proj_4.tif and proj_6.tif"),
    ("size", "proj_3.tif: image of 10 x 13 (rows x columns), expected 10 x 14 like proj_0.tif"),
    ("count", "holds 11 images of 10 x 14 (rows x columns), expected 12"),
    ("flat", "flat.tif: flat field not brighter than the dark field"),
    ("flat shape", "flat.tif: shape (1, 10, 13), expected the detector's (10, 14)"),
])
def test_bad_scanner_input_one_line_nothing_written(tmp_path, acquisition, capsys, case, message):
    geometry, p, flat, dark, counts = acquisition
    _tiff_folder(tmp_path / "views", counts)
    if case == "missing":
        os.remove(tmp_path / "views" / "proj_5.tif")
    elif case == "size":
        tifffile.imwrite(tmp_path / "views" / "proj_3.tif", counts[3][:, :13])
    elif case == "count":
        os.remove(tmp_path / "views" / "proj_11.tif")
    tifffile.imwrite(tmp_path / "flat.tif", (dark - 1 if case == "flat" else flat[:, :13] if case == "flat shape"
                                             else flat).astype(np.float32))
    tifffile.imwrite(tmp_path / "dark.tif", dark.astype(np.float32))
    cfg = _config(tmp_path, "views", "input file flat: flat.tif\ninput file dark: dark.tif\n")
    assert main(["backproject", cfg, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not (tmp_path / "out.h5").exists()


def test_cbct_preprocess_writes_line_integrals_with_their_geometry(tmp_path, acquisition, capsys):
    from cbct import io
    from cbct.preprocess import bin_detector, crop_detector

    geometry, p, flat, dark, counts = acquisition
    _tiff_folder(tmp_path / "views", counts)
    tifffile.imwrite(tmp_path / "flat.tif", flat.astype(np.float32))
    tifffile.imwrite(tmp_path / "dark.tif", dark.astype(np.float32))
    mask = np.zeros((NV, NU), np.uint8)
    mask[4, 7] = 1
    tifffile.imwrite(tmp_path / "bad.tif", mask)
    cfg = _config(tmp_path, "views", "input file flat: flat.tif\ninput file dark: dark.tif\nbad pixel mask: bad.tif\n"
                                     "detector crop: 0 10 1 13\ndetector binning: 2\n")
    assert main(["preprocess", cfg, "--output", str(tmp_path / "p.h5")]) == 0
    assert "0 non-positive I - dark value(s) clipped" in capsys.readouterr().err
    got, stored = io.read_projections(tmp_path / "p.h5")
    want, g = bin_detector(*crop_detector(p, geometry, (0, 10, 1, 13)), 2)
    assert stored == g and got.shape == (N_VIEWS, 5, 6)
    error = np.abs(got - want)
    assert error[:, 2, 3].max() < 1e-2  # the bin holding the interpolated bad pixel (row 4, column 7 -> bin 2, 3)
    error[:, 2, 3] = 0
    assert error.max() < 1e-4  # elsewhere only the rounding of the counts to integers
    # a volume format is refused before anything is read
    assert main(["preprocess", cfg, "--output", str(tmp_path / "p.nrrd"), "--quiet"]) == 2
    assert "files hold volumes" in capsys.readouterr().err and not (tmp_path / "p.nrrd").exists()


def _dxchange(path, counts, flat, dark, theta=None):
    with h5py.File(path, "w") as f:
        f["exchange/data"] = counts
        f["exchange/data_white"] = flat[None]
        f["exchange/data_dark"] = dark[None]
        if theta is not None:
            f["exchange/theta"] = theta


def test_dxchange_theta_gives_the_circular_geometry(tmp_path, acquisition):
    """``input file angles`` naming the DXchange file takes /exchange/theta: the same geometry
    and the same volume as the angles written to a text file."""
    from cbct.config import check_backproject_files, load_config

    geometry, p, flat, dark, counts = acquisition
    theta = ANGLES[::-1] + 0.25  # not the text file's angles: the geometry must come from theta
    _dxchange(tmp_path / "scan.h5", counts, flat, dark, theta)
    cfg_file = _config(tmp_path, "scan.h5")
    text = (tmp_path / "scan.cfg").read_text().replace("input file angles: angles.txt", "input file angles: scan.h5")
    (tmp_path / "scan.cfg").write_text(text)
    cfg = load_config(cfg_file)
    check_backproject_files(cfg)  # the same file: nothing to compare
    np.testing.assert_array_equal(cfg.angles_deg, theta)
    want = circular_geometry(np.deg2rad(theta), 100.0, 160.0, (1.0, 1.0), (NV, NU))
    for field in ("source", "detector", "u", "v"):
        np.testing.assert_array_equal(getattr(cfg.geometry, field), getattr(want, field))
    np.savetxt(tmp_path / "theta.txt", theta)
    (tmp_path / "text.cfg").write_text(text.replace("input file angles: scan.h5", "input file angles: theta.txt")
                                           .replace("output file: out.h5", "output file: text.h5"))
    assert main(["backproject", cfg_file, "--quiet"]) == 0
    assert main(["backproject", str(tmp_path / "text.cfg"), "--quiet"]) == 0
    with h5py.File(tmp_path / "out.h5") as a, h5py.File(tmp_path / "text.h5") as b:
        np.testing.assert_array_equal(a["volume"][()], b["volume"][()])


@pytest.mark.parametrize("theta, message", [
    (ANGLES + 0.004, None),  # angles written with two decimals: within 0.01 degree
    (ANGLES - 360.0, None),  # the same angles, another turn
    (np.where(np.arange(N_VIEWS) == 5, ANGLES + 1.0, ANGLES), "scan.h5: /exchange/theta differs from "),
    (ANGLES[:-1], "scan.h5: /exchange/theta holds 11 angles, but "),
])
def test_dxchange_theta_is_checked_against_the_angles_file(tmp_path, acquisition, theta, message):
    from cbct.config import check_backproject_files, load_config

    geometry, p, flat, dark, counts = acquisition
    _dxchange(tmp_path / "scan.h5", counts, flat, dark, theta)
    cfg = load_config(_config(tmp_path, "scan.h5"))
    if message is None:
        check_backproject_files(cfg)
        return
    with pytest.raises(ValueError) as info:
        check_backproject_files(cfg)
    text = str(info.value)
    assert message in text and "\n" not in text
    assert "line 2: 'input file angles'" in text and "angles.txt" in text
    assert "give 'input file angles: scan.h5'" in text
    if "differs" in message:
        assert "1 of 12 views, first at view 5 (151 vs 150 degrees" in text


def test_dxchange_theta_refusals_one_line_nothing_written(tmp_path, acquisition, capsys):
    geometry, p, flat, dark, counts = acquisition
    _dxchange(tmp_path / "scan.h5", counts, flat, dark, ANGLES + 2.0)
    cfg = _config(tmp_path, "scan.h5")
    assert main(["backproject", cfg, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "scan.h5: /exchange/theta differs from" in err and "12 of 12 views" in err and "\n" not in err
    assert not (tmp_path / "out.h5").exists()
    # angles taken from a file without theta, or with the wrong count
    for theta, message in ((None, "scan.h5: no dataset /exchange/theta (the view angles in degrees)"),
                           (ANGLES[:-1], "scan.h5: /exchange/theta holds 11 angles, expected 12 (one per projection)")):
        _dxchange(tmp_path / "scan.h5", counts, flat, dark, theta)
        text = (tmp_path / "scan.cfg").read_text().replace("input file angles: angles.txt", "input file angles: scan.h5")
        (tmp_path / "scan.cfg").write_text(text)
        assert main(["backproject", cfg, "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err
        assert not (tmp_path / "out.h5").exists()


def _makes_sparse_files(folder) -> bool:
    """Whether a file with a 256 MiB hole takes (almost) no disk in ``folder``."""
    probe = os.path.join(folder, "sparse-probe")
    with open(probe, "wb") as f:
        f.seek(256 * 2**20)
        f.write(b"\0")
    try:
        return getattr(os.stat(probe), "st_blocks", None) is not None and os.stat(probe).st_blocks * 512 < 2**20
    finally:
        os.remove(probe)


def test_bigtiff_beyond_4_gib_streams_view_by_view(tmp_path):
    """A 4.02 GiB BigTIFF stack (514 pages of 2048 x 2048 uint16) whose last pages lie past the
    4 GiB offset, one page straddling it.  Written sparse (tifffile's empty pages, three pages
    filled through a memory map: ~25 MB on disk, ~1 s), so it runs wherever the temporary
    folder makes sparse files; elsewhere it would write 4 GiB and runs only with
    CBCT_LARGE_TESTS=1.  Views are read one block at a time: the reader's peak allocation is a
    few views, not the file."""
    import tracemalloc

    if not _makes_sparse_files(tmp_path) and os.environ.get("CBCT_LARGE_TESTS") != "1":
        pytest.skip("the temporary folder does not make sparse files, so this test would write 4 GiB; "
                    "run it with CBCT_LARGE_TESTS=1")
    n, nv, nu = 514, 2048, 2048
    path = str(tmp_path / "big.tif")
    tifffile.imwrite(path, shape=(n, nv, nu), dtype="uint16", bigtiff=True)  # pages with no data written
    assert os.path.getsize(path) > 4 * 2**30
    with tifffile.TiffFile(path) as tif:
        extents = [(int(p.dataoffsets[0]), int(p.databytecounts[0])) for p in tif.pages]
    straddling = [k for k, (o, c) in enumerate(extents) if o < 2**32 < o + c]
    assert len(straddling) == 1 and extents[n - 2][0] > 2**32  # offsets only BigTIFF can hold
    middle = straddling[0]
    want = {}
    for k in (0, middle, n - 1):
        image = (np.arange(nv * nu, dtype=np.uint32).reshape(nv, nu) * (2 * k + 3) + k) % 65521
        want[k] = image.astype(np.uint16)
        page = np.memmap(path, mode="r+", dtype="<u2", offset=extents[k][0], shape=(nv, nu))
        page[:] = want[k]
        page.flush()
        del page
    peaks = []  # what each read allocates at its peak (the comparisons' temporaries excluded)

    def read(reader, a, b):
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        views = reader.read(a, b)
        peaks.append((b - a, tracemalloc.get_traced_memory()[1] - base))
        return views

    tracemalloc.start()
    try:
        with open_scan_reader(path) as reader:
            assert reader.shape == (n, nv, nu)
            for k in (0, middle):
                np.testing.assert_array_equal(read(reader, k, k + 1)[0], want[k])
            block = read(reader, n - 2, n)
            assert not block[0].any()  # an empty page (a hole in the file) reads as zeros
            np.testing.assert_array_equal(block[1], want[n - 1])
    finally:
        tracemalloc.stop()
    view_bytes = nv * nu * 4  # one float32 view as the reader returns it
    # the block returned plus one page being decoded: views, never the 4 GiB file
    for count, peak in peaks:
        assert peak < (count + 1) * view_bytes, f"reading {count} view(s) allocated {peak / 2**20:.0f} MiB"
