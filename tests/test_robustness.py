"""Robustness: fuzzed parsers, clear failures, interrupted and resumed runs.

* Hypothesis fuzzes every parser -- the appendix config file, angles and pose files, the
  ``cbct plan`` cost-matrix and view CSVs, HDF5 inputs (random layouts, dtypes, attributes,
  truncated and garbage files) and the study TOML: each input is either accepted or rejected
  with a ``ValueError`` (API) / exit status 2 and exactly one ``cbct ...: error:`` line (CLI),
  never a traceback.  Example counts are small so CI stays fast (``CBCT_FUZZ_EXAMPLES`` raises
  them; ``CBCT_FUZZ_RANDOM=1`` explores new examples instead of the fixed ones).
* Clear failures: a GPU asked for but absent, truncated files, voxels behind the source.
* Interrupt safety: ``cbct backproject`` and ``cbct study`` killed (SIGKILL, SIGTERM, SIGINT)
  leave either nothing or the previous file at every output path, never a partial one, and
  ``cbct study --resume`` reuses exactly the cases that had finished.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cbct import io
from cbct.config import ALL_KEYS, load_config

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# where the cbct under test comes from (the installed copy, or this tree): subprocesses use the same
PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(io.__file__)))

FUZZ = settings(
    max_examples=int(os.environ.get("CBCT_FUZZ_EXAMPLES", "40")),
    deadline=None,
    derandomize=os.environ.get("CBCT_FUZZ_RANDOM", "") in ("", "0"),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    database=None,
)


from _helpers import run_cli  # noqa: E402


def assert_clean(status, stderr, command, *, strict=True):
    """Accepted (0) or rejected with exactly one error line (the last; with ``strict`` the only one)."""
    assert "Traceback" not in stderr, stderr
    assert status in (0, 2), (status, stderr)
    if status == 2:
        lines = stderr.rstrip("\n").split("\n")
        errors = [line for line in lines if line.startswith(f"cbct {command}: error: ")]
        assert len(errors) == 1 and lines[-1] == errors[0], stderr
        if strict:
            assert len(lines) == 1, stderr
        assert len(errors[0]) > len(f"cbct {command}: error: ") + 5, stderr


def assert_one_line_value_error(call):
    """``call()`` succeeds or raises a ValueError with a one-line message."""
    try:
        return call()
    except ValueError as exc:
        text = str(exc)
        assert text and "\n" not in text, repr(text)
        return None


# text without path separators, so fuzzed file names stay inside the test folder
SAFE_TEXT = st.text(alphabet=st.characters(blacklist_characters="/\\\x00", blacklist_categories=("Cs",)), max_size=14)
NUMBER_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**20), 10**20).map(str),
    st.sampled_from(["0", "-1", "1e400", "-1e-400", "nan", "inf", "-inf", "1.5", "0x10", "1_000", "2.", ".5", "+3", "١٢"]),
)
TOKEN = st.one_of(NUMBER_TEXT, SAFE_TEXT)


# -- the appendix config file ---------------------------------------------------------------------
def _scan_folder(folder):
    """A valid small scan: 24 views of 20 x 16 pixels, a 12^3 volume of 1 mm."""
    n_views, nu, nv = 24, 20, 16
    (folder / "angles.txt").write_text("".join(f"{a!r}\n" for a in (np.arange(n_views) * 15.0).tolist()))
    np.random.default_rng(0).random((n_views, nv, nu), dtype=np.float32).astype("<f4").tofile(folder / "proj.raw")
    lines = {
        "input file volume": "proj.raw", "input file angles": "angles.txt", "output file": "recon.raw",
        "number of projections": "24", "voxel size (isotropic)": "1", "isocenter": "-5.5",
        "detector element size x (mm)": "1.5", "detector element size y (mm)": "1.5", "number of detectors x": "20",
        "number of detectors y": "16", "source to isocenter": "100", "isocenter to detector": "50", "volume size": "12",
        "device": "cpu",
    }
    return lines


VALUE = st.one_of(NUMBER_TEXT, SAFE_TEXT, st.sampled_from([
    "", "cuda", "cuda:7", "auto", "hann", "Ram-Lak", "proj.raw", "angles.txt", "recon.h5", "recon.tif", "scan.cfg",
    "no_such_file.txt", "proj.h5", "..", ".", "recon.xyz", "recon.raw", "100000", "3", "1e-9"]))
MUTATION = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(sorted(ALL_KEYS)), VALUE),
    st.tuples(st.just("set"), st.sampled_from(sorted(ALL_KEYS)), VALUE),
    st.tuples(st.just("set"), st.sampled_from(sorted(ALL_KEYS)), VALUE),
    st.tuples(st.just("drop"), st.sampled_from(sorted(ALL_KEYS)), st.just("")),
    st.tuples(st.just("twice"), st.sampled_from(sorted(ALL_KEYS)), VALUE),
    st.tuples(st.just("junk"), SAFE_TEXT, SAFE_TEXT),
)


@FUZZ
@given(mutations=st.lists(MUTATION, min_size=1, max_size=3))
def test_fuzzed_appendix_configs_are_accepted_or_rejected_in_one_line(mutations):
    with tempfile.TemporaryDirectory() as d:
        from pathlib import Path

        folder = Path(d)
        lines = _scan_folder(folder)
        extra = []
        for kind, key, value in mutations:
            if kind == "set":
                lines[key] = value
            elif kind == "drop":
                lines.pop(key, None)
            elif kind == "twice":
                extra.append(f"{key}: {value}")
            else:
                extra.append(f"{key}{value}")
        text = "".join(f"{k}: {v}\n" for k, v in lines.items()) + "".join(f"{e}\n" for e in extra)
        cfg = folder / "scan.cfg"
        cfg.write_text(text, encoding="utf-8", errors="surrogatepass")
        assert_one_line_value_error(lambda: load_config(cfg))
        status, out, err = run_cli(["backproject", str(cfg), "-q"])
        assert_clean(status, err, "backproject")
        if status == 0:
            assert os.path.exists(load_config(cfg).output_path)


@FUZZ
@given(text=st.text(max_size=200))
def test_arbitrary_text_as_a_config_file(text):
    assert_one_line_value_error(lambda: load_config(text=text, base_dir=tempfile.gettempdir(), geometry=False))


# -- angles and pose files ------------------------------------------------------------------------
LINE_OF_TOKENS = st.lists(TOKEN, min_size=0, max_size=14).map(lambda t: " ".join(t))


@FUZZ
@given(lines=st.lists(st.one_of(LINE_OF_TOKENS, st.lists(NUMBER_TEXT, min_size=12, max_size=12).map(", ".join),
                                st.just("# comment"), st.just("")), max_size=6),
       count=st.one_of(st.none(), st.integers(0, 6)), raw=st.binary(max_size=40), use_raw=st.booleans())
def test_fuzzed_pose_and_angle_files(lines, count, raw, use_raw):
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "poses.txt")
        with open(path, "wb") as f:
            f.write(raw if use_raw else "\n".join(lines).encode("utf-8", "surrogatepass"))
        g = assert_one_line_value_error(lambda: io.read_poses(path, (8, 10), expected_count=count))
        if g is not None:
            assert np.all(np.isfinite(g.to_cone_vec())) and (count is None or g.n_views == count)
        assert_one_line_value_error(lambda: io.read_cone_vec(path, (8, 10)))
        a = assert_one_line_value_error(lambda: io.read_angles(path, expected_count=count))
        if a is not None:
            assert np.all(np.isfinite(a))


# -- cbct plan CSVs ---------------------------------------------------------------------------------
CELL = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr), st.integers(-5, 100).map(str),
                 st.sampled_from(["", " ", "x", "1e999", "-0", "nan"]), SAFE_TEXT)


@FUZZ
@given(rows=st.lists(st.lists(CELL, min_size=0, max_size=6), min_size=0, max_size=6),
       square=st.booleans(), method=st.sampled_from(["exact", "nearest", "to-the-right", "local", "bnb"]),
       sep=st.sampled_from([",", ";", ", "]))
def test_fuzzed_cost_matrices(rows, square, method, sep):
    if square and rows:  # often a square numeric matrix, so the solvers run too
        n = len(rows)
        rng = np.random.default_rng(len(rows))
        m = rng.uniform(0, 10, (n, n))
        m = m + m.T
        rows = [[repr(float(v)) if (i + j) % 5 or not r else r[0] for j, v in enumerate(row)]
                for i, (row, r) in enumerate(zip(m, rows))]
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "costs.csv")
        with open(path, "w", encoding="utf-8", errors="surrogatepass") as f:
            f.write("\n".join(sep.join(r) for r in rows))
        from planning.views import read_costs_csv

        assert_one_line_value_error(lambda: read_costs_csv(path))
        status, out, err = run_cli(["plan", "--costs", path, "--method", method, "--time-limit", "2", "--json"])
        assert_clean(status, err, "plan")
        if status == 0:
            result = json.loads(out)
            assert sorted(result["order"]) == list(range(len(rows)))


JOINTS = {"utr": 5, "pa10": 6, "both": 11}


@st.composite
def view_files(draw):
    robot = draw(st.sampled_from(sorted(JOINTS)))
    n = JOINTS[robot]
    if draw(st.booleans()):  # the right number of joint columns, maybe a view column
        header = [f"j{k}" for k in range(n)] + (["view"] if draw(st.booleans()) else [])
    else:
        header = draw(st.lists(st.sampled_from(["s1", "s2", "t3", "s4", "t5", "view", "", "x"]), max_size=12))
    width = len(header) if draw(st.booleans()) else draw(st.integers(0, 12))
    good = st.floats(-2, 2).map(repr)
    rows = draw(st.lists(st.lists(st.one_of(good, good, good, CELL), min_size=width, max_size=width), max_size=5))
    return header, rows, robot


@FUZZ
@given(spec=view_files(), degrees=st.booleans())
def test_fuzzed_view_configuration_files(spec, degrees):
    header, rows, robot = spec
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "views.csv")
        with open(path, "w", encoding="utf-8", errors="surrogatepass") as f:
            f.write("\n".join([",".join(header)] + [",".join(r) for r in rows]))
        argv = ["plan", "--views", path, "--robot", robot, "--method", "nearest", "--json"] + (["--degrees"] if degrees else [])
        status, out, err = run_cli(argv)
        assert_clean(status, err, "plan")


# -- HDF5 inputs ----------------------------------------------------------------------------------
DTYPES = ["<f4", ">f8", "<i2", "u1", "?", "<c8", "S4"]
ATTR = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    st.lists(st.integers(-3, 3), max_size=4),
    SAFE_TEXT,
    st.floats(allow_nan=True),
)


@st.composite
def hdf5_files(draw):
    """(builder(path), what) for random HDF5 layouts, truncated copies and garbage."""
    kind = draw(st.sampled_from(["volume", "projections", "volume", "projections", "empty", "truncated", "garbage",
                                 "group"]))
    # mostly 3-D, often exactly the shapes the scan expects
    shape = tuple(draw(st.one_of(
        st.just((12, 12, 12) if kind == "volume" else (24, 16, 20)),
        st.lists(st.integers(0, 5), min_size=3, max_size=3),
        st.lists(st.integers(0, 5), min_size=0, max_size=4))))
    dtype = draw(st.sampled_from(DTYPES))
    attrs = draw(st.dictionaries(st.sampled_from(["voxel_size_mm", "origin_mm", "units", "detector_shape"]), ATTR,
                                 max_size=3))
    geometry = draw(st.one_of(st.none(), st.dictionaries(
        st.sampled_from(["source", "detector", "u", "v", "junk"]),
        st.tuples(st.one_of(st.just([24, 3]), st.lists(st.integers(0, 5), min_size=0, max_size=3)),
                  st.sampled_from(DTYPES)), max_size=5)))
    detector_shape = draw(st.one_of(st.none(), st.just([16, 20]), st.lists(st.integers(-1, 6), max_size=3), SAFE_TEXT))
    cut = draw(st.floats(0.0, 1.0))
    garbage = draw(st.binary(max_size=64))
    fill = draw(st.sampled_from([0.5, np.nan, np.inf, -1e30]))

    def build(path):
        import h5py

        if kind == "garbage":
            with open(path, "wb") as f:
                f.write(b"\x89HDF\r\n\x1a\n" + garbage)
            return
        if kind == "truncated":
            from cbct.geometry import VolumeGrid

            io.write_volume(path, np.full((4, 3, 5), fill, np.float32), VolumeGrid((4, 3, 5), 1.0))
            size = os.path.getsize(path)
            with open(path, "r+b") as f:
                f.truncate(int(size * cut))
            return
        with h5py.File(path, "w") as f:
            if kind in ("volume", "projections"):
                data = np.zeros(shape, dtype=dtype) if dtype != "S4" else np.array(np.zeros(shape), dtype="S4")
                if data.dtype.kind == "f" and data.size:
                    data.flat[0] = fill
                d = f.create_dataset(kind, data=data)
                for key, value in attrs.items():
                    d.attrs[key] = value
            elif kind == "group":
                f.create_group("volume")
                f.create_group("projections")
            if geometry is not None:
                g = f.create_group("geometry")
                for name, (gshape, gdtype) in geometry.items():
                    g.create_dataset(name, data=np.ones(tuple(gshape), dtype=gdtype if gdtype != "S4" else "<f8"))
                if detector_shape is not None:
                    g.attrs["detector_shape"] = detector_shape

    return build, kind


def _read_all(reader):
    with reader:
        if reader.shape[0]:
            reader.read(0, reader.shape[0])


@FUZZ
@given(spec=hdf5_files())
def test_fuzzed_hdf5_inputs(spec):
    build, kind = spec
    with tempfile.TemporaryDirectory() as d:
        from pathlib import Path

        folder = Path(d)
        path = str(folder / "input.h5")
        build(path)
        for call in (lambda: io.read_volume(path), lambda: io.read_projections(path), lambda: io.volume_file_shape(path),
                     lambda: io.projections_file_shape(path), lambda: io.projections_file_geometry(path),
                     lambda: io.provenance_h5(path), lambda: _read_all(io.open_volume_reader(path)),
                     lambda: _read_all(io.open_projections_reader(path))):
            assert_one_line_value_error(call)
        # and through the command line, as a volume to project and as projections to reconstruct
        lines = _scan_folder(folder)
        lines["input file volume"] = "input.h5"
        cfg = folder / "scan.cfg"
        cfg.write_text("".join(f"{k}: {v}\n" for k, v in lines.items()))
        status, _, err = run_cli(["backproject", str(cfg), "-q"])
        assert_clean(status, err, "backproject")
        status, _, err = run_cli(["project", str(cfg), path, "-o", str(folder / "out.h5"), "-q"])
        assert_clean(status, err, "project")


# -- the study TOML -------------------------------------------------------------------------------
TOML_VALUE = st.recursive(
    st.one_of(st.integers(-3, 600), st.integers(-3, 600), st.sampled_from(['"cpu"', '"analytic"', '"raymarch"', '"hann"',
                                                                           '"uniform"', '"robot"', "[2, 3]", "[64, 32]"]),
              st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
              SAFE_TEXT.map(lambda t: json.dumps(t, ensure_ascii=False))),
    lambda inner: st.lists(inner, max_size=3).map(lambda xs: "[" + ", ".join(map(str, xs)) + "]"),
    max_leaves=5,
).map(lambda v: {True: "true", False: "false"}.get(v, v) if isinstance(v, bool) else v)


def _toml_scalar(v):
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == float("inf") else ("-inf" if v == float("-inf") else repr(v)))
    return str(v)


STUDY_KEYS = ["size", "voxel_size_mm", "views", "detector", "seeds", "seed", "cases", "projector", "ray_steps",
              "filter", "cutoff", "supersample", "mtf", "mtf_frequencies", "device", "phantom_volume", "noise_i0",
              "noise_electronic_sigma", "noise_density", "bogus"]
CASE_KEYS = ["number", "name", "kind", "position_um", "position_mm", "orientation_deg", "dh_residual_mm", "encoder",
             "unknown"]


@FUZZ
@given(study=st.dictionaries(st.sampled_from(STUDY_KEYS), TOML_VALUE, max_size=4),
       cases=st.lists(st.dictionaries(st.sampled_from(CASE_KEYS), TOML_VALUE, max_size=4), max_size=2),
       junk=st.one_of(st.just(""), SAFE_TEXT))
def test_fuzzed_study_configs(study, cases, junk):
    from cbct.study import StudyConfig, load_config as load_study

    text = "[study]\n" + "".join(f"{k} = {_toml_scalar(v)}\n" for k, v in study.items())
    for case in cases:
        text += "[[case]]\n" + "".join(f"{k} = {_toml_scalar(v)}\n" for k, v in case.items())
    text += junk + "\n"
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "study.toml")
        with open(path, "w", encoding="utf-8", errors="surrogatepass") as f:
            f.write(text)
        config = assert_one_line_value_error(lambda: load_study(path))
        if config is not None:
            assert isinstance(config, StudyConfig)
            assert_one_line_value_error(lambda: _dry_run(config))
        # the command line stops at the config or at --out, never running a study here
        status, _, err = run_cli(["study", "--config", path, "--out", os.path.join(d, "no", "such", "out"), "--quiet"])
        assert status == 2
        assert_clean(status, err, "study")


def _dry_run(config):
    """What a study does with its configuration before the heavy work: the scan, each case's
    perturbed poses (robot cases on three views), the device, the filter."""
    from cbct.device import resolve_device
    from cbct.fdk import _canonical_filter
    from cbct.study import actual_geometry, nominal_scan

    nominal, grid = nominal_scan(config)
    resolve_device(config.device if config.device != "cuda" else "cpu")
    _canonical_filter(config.filter)
    for case in config.selected_cases():
        actual_geometry(case, nominal[:3] if case.kind == "robot" else nominal, config.seed)
    return grid


def test_study_option_errors_name_the_option_and_nothing_runs(tmp_path):
    """``--cases ""`` used to run every case and ``--ray-steps`` without the ray-marcher was
    ignored (both ran the whole study); errors named StudyConfig fields (``voxel_size_mm``)."""
    out = tmp_path / "study-out"
    (tmp_path / "s.toml").write_text('[study]\nsize = "abc"\n')
    expected = {
        ("--cases", ""): "--cases: expected at least one case number, got ''",
        ("--ray-steps", "64"): "--ray-steps: only used with --projector raymarch",
        ("--voxel-size", "0"): "--voxel-size: expected a positive number, got 0.0",
        ("--size", "-4"): "--size: expected a positive integer, got -4",
        ("--cases", "2,9"): "--cases: unknown case number(s) [9]; defined: [1, 2, 3, 4, 5, 6, 7, 8]",
        ("--phantom-blur", "-1"): "--phantom-blur: expected a non-negative number (Gaussian sigma in mm), got -1.0",
        ("--projector", "raymarch"): "--projector: the life-size head",
        ("--config", str(tmp_path / "s.toml")): "s.toml: size: expected a positive integer, got 'abc'",  # the file's key
        ("--config", str(tmp_path / "s.toml"), "--size", "0"): "--size: expected a positive integer, got 0",  # the option's
    }
    for argv, message in expected.items():
        status, stdout, err = run_cli(["study", *argv, "--out", str(out), "--quiet"])
        assert_clean(status, err, "study")
        assert status == 2 and message in err and stdout == "", (argv, err)
        assert not out.exists()


def test_plan_and_calibrate_errors_name_the_option(tmp_path, monkeypatch):
    """Missing input files read '[Errno 2] No such file or directory: ...', a missing output
    folder for --write-measurements named a hidden temporary file after the whole simulation,
    and the planners' / calibration's Python parameter names (start, n_fit) stood for options."""
    missing = str(tmp_path / "nothere.csv")
    expected = {
        ("plan", "--costs", missing): f"--costs: {missing}: file does not exist",
        ("plan", "--configs", str(tmp_path)): f"--configs: {tmp_path}: is not a file",
        ("plan", "--views", missing): f"--views: {missing}: file does not exist",
        ("plan", "--random-views", "5", "--start", "7"): "--start: expected a view index in 0..4, got 7",
        ("calibrate", "--measurements", missing): f"--measurements: {missing}: file does not exist",
        ("calibrate", "--load", "5kg", "--write-measurements", str(tmp_path / "no" / "m.csv")):
            f"--write-measurements: output folder {tmp_path / 'no'} does not exist",
        ("calibrate", "--poses", "5"): "--fit-poses: expected at most --poses (5), got 40",
        ("calibrate", "--noise-mm", "-1"): "--noise-mm: expected a non-negative number, got -1.0",
        ("calibrate", "--bogus"): "unrecognized arguments: --bogus (see 'cbct calibrate --help')",
    }
    for argv, message in expected.items():
        status, stdout, err = run_cli(argv)
        assert_clean(status, err, argv[0])
        assert status == 2 and err == f"cbct {argv[0]}: error: {message}\n" and stdout == "", (argv, err)
    # a written measurements file is an ordinary file (it was created 0600 by mkstemp) that reads back
    out = tmp_path / "m.csv"
    status, stdout, err = run_cli(["calibrate", "--load", "5kg", "--write-measurements", str(out), "-q"])
    assert status == 0 and out.stat().st_mode & 0o777 == 0o666 & ~_current_umask()
    assert [f for f in os.listdir(tmp_path) if f.startswith(".")] == []
    assert len(out.read_text().splitlines()) == 51  # header + 50 poses
    # any other OSError with a file name: 'FILE: reason', without the errno
    import cbct.commands.plan as plan_command

    def refuse(args):
        raise PermissionError(13, "Permission denied", "/data/costs.csv")

    monkeypatch.setattr(plan_command, "run", refuse)
    status, _, err = run_cli(["plan", "--random-views", "3"])
    assert (status, err) == (2, "cbct plan: error: /data/costs.csv: Permission denied\n")


def _current_umask():
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# -- clear failures -------------------------------------------------------------------------------
def _write_cfg(folder, lines):
    cfg = folder / "scan.cfg"
    cfg.write_text("".join(f"{k}: {v}\n" for k, v in lines.items()))
    return cfg


def test_geometry_constructors_name_the_argument():
    """A string grid size raised numpy's UFuncTypeError, a 3-value pixel pitch a broadcasting error."""
    from cbct.geometry import VolumeGrid, circular_geometry

    for call, message in [
        (lambda: VolumeGrid("16", 1.0), "grid shape: expected a scalar or 3 numbers, got '16'"),
        (lambda: VolumeGrid(16, "0.5"), "voxel_size_mm: expected a scalar or 3 numbers, got '0.5'"),
        (lambda: VolumeGrid(16, 1.0, (0.0, None, 0.0)), "origin_mm: expected a scalar or 3 numbers"),
        (lambda: circular_geometry([0.0, 1.0], 600.0, 1100.0, (0.4, 0.8, 1.0), (4, 6)),
         "pixel_pitch_mm: expected du or (du, dv) in mm, got (0.4, 0.8, 1.0)"),
        (lambda: circular_geometry([0.0], 600.0, 1100.0, 0.4, (4, 6), detector_offset_mm=(1.0, 2.0, 3.0)),
         "detector_offset_mm: expected (offset_u, offset_v) in mm"),
    ]:
        with pytest.raises(ValueError) as info:
            call()
        assert str(info.value).startswith(message), str(info.value)
    # numpy scalars and a (du, dv) array still work, with the values given
    grid = VolumeGrid(np.int64(16), np.float32(0.5))
    assert grid.shape == (16, 16, 16) and grid.origin_mm == (-3.75,) * 3
    g = circular_geometry([0.0], 600.0, 1100.0, np.array([0.4, 0.8]), (4, 6), detector_offset_mm=2.0)
    np.testing.assert_allclose(g.pixel_pitch_mm, [[0.4, 0.8]])
    np.testing.assert_allclose(g.detector, [[-500.0, 2.0, 2.0]])  # offsets along u = (0, 1, 0) and v = (0, 0, 1)


def test_gpu_asked_for_but_absent_is_one_line(tmp_path):
    from cbct.device import cuda_available

    if cuda_available():
        pytest.skip("a CUDA device is present")
    cfg = _write_cfg(tmp_path, _scan_folder(tmp_path))
    status, _, err = run_cli(["backproject", str(cfg), "--device", "cuda"])
    assert_clean(status, err, "backproject")
    assert status == 2 and "no CUDA GPU is available" in err
    # every command names the option once and gives command-line advice (not "device: ... device='cpu'")
    absent = "--device: 'cuda' was asked for but no CUDA GPU is available (use --device cpu)\n"
    for argv in (["backproject", str(cfg), "--device", "cuda"], ["project", str(cfg), "--phantom", "ball", "--device", "cuda"],
                 ["phantom", "ball", str(tmp_path / "b.h5"), "--size", "4", "--device", "cuda"],
                 ["study", "--size", "8", "--views", "8", "--out", str(tmp_path / "s"), "--device", "cuda"]):
        status, _, err = run_cli(argv)
        assert (status, err) == (2, f"cbct {argv[0]}: error: {absent}")
    status, _, err = run_cli(["backproject", str(cfg), "--device", "gpu"])
    assert err == "cbct backproject: error: --device: expected cpu, cuda or cuda:N, got 'gpu'\n"
    lines = _scan_folder(tmp_path)
    lines["device"] = "cuda"
    status, _, err = run_cli(["backproject", str(_write_cfg(tmp_path, lines))])
    assert err.endswith("line 14: 'device': 'cuda' was asked for but no CUDA GPU is available (use --device cpu)\n"), err
    assert not any(os.path.exists(tmp_path / f) for f in ("recon.raw", "b.h5", "s"))


def test_truncated_inputs_are_one_line_errors(tmp_path):
    lines = _scan_folder(tmp_path)
    cfg = _write_cfg(tmp_path, lines)
    with open(tmp_path / "proj.raw", "r+b") as f:
        f.truncate(24 * 16 * 20 * 4 - 7)
    status, _, err = run_cli(["backproject", str(cfg)])
    assert_clean(status, err, "backproject")
    assert status == 2 and "has 30713 bytes, expected 30720" in err
    # an HDF5 volume cut short
    from cbct.geometry import VolumeGrid

    io.write_volume(tmp_path / "vol.h5", np.ones((12, 12, 12), np.float32), VolumeGrid(12, 1.0))
    size = os.path.getsize(tmp_path / "vol.h5")
    with open(tmp_path / "vol.h5", "r+b") as f:
        f.truncate(size // 2)
    status, _, err = run_cli(["project", str(cfg), str(tmp_path / "vol.h5"), "-o", str(tmp_path / "p.h5")])
    assert_clean(status, err, "project")
    assert status == 2 and "vol.h5" in err and not os.path.exists(tmp_path / "p.h5")
    # a raw file that shrinks while it is being read
    raw = tmp_path / "p.raw"
    np.ones((4, 3, 5), "<f4").tofile(raw)
    reader = io.open_projections_reader(str(raw), (4, 3, 5))
    with open(raw, "r+b") as f:
        f.truncate(100)
    with pytest.raises(ValueError, match="truncated while reading"):
        reader.read(0, 4)
    reader.close()


def test_voxels_behind_the_source_are_one_line_errors(tmp_path):
    lines = _scan_folder(tmp_path)
    lines["volume size"] = "200"  # 200 mm cube: its corners are behind a source 100 mm from the isocentre
    lines["isocenter"] = "-99.5"
    cfg = _write_cfg(tmp_path, lines)
    status, _, err = run_cli(["backproject", str(cfg), "--memory", "1GB"])
    assert_clean(status, err, "backproject")
    assert status == 2 and "some voxels lie behind (or on the plane of) the source" in err
    assert not os.path.exists(tmp_path / "recon.raw")


def test_non_finite_volumes_are_refused_by_the_streaming_projector(tmp_path):
    """``cbct project`` of a volume holding NaN/Inf used to write all-NaN projections (exit 0);
    the in-memory ``cbct.forward_project`` already refused it."""
    from cbct.geometry import VolumeGrid
    from cbct.streaming import forward_project_streaming

    lines = _scan_folder(tmp_path)
    lines.update({"volume size": "40", "voxel size (isotropic)": "0.3", "isocenter": "-5.85"})
    cfg = _write_cfg(tmp_path, lines)
    volume = np.zeros((40, 40, 40), "<f4")
    volume[27, 3, 4] = np.nan
    volume.tofile(tmp_path / "vol.raw")
    out = tmp_path / "p.raw"
    for extra in ([], ["--memory", "400KB"]):  # resident, and swept in z-slabs
        status, _, err = run_cli(["project", str(cfg), str(tmp_path / "vol.raw"), "-o", str(out), "-q", *extra])
        assert_clean(status, err, "project")
        assert status == 2 and "vol.raw: contains NaN or Inf values (first in z-plane 27)" in err, err
        assert not os.path.exists(out)
    config = load_config(cfg)
    assert config.grid == VolumeGrid(40, 0.3)
    volume[27, 3, 4] = 0.0
    volume[30, 0, 0] = -np.inf
    volume.tofile(tmp_path / "vol.raw")
    # the array read in place, the file whole, and the file in z-slabs
    for source, budget in ((volume, None), (str(tmp_path / "vol.raw"), None), (str(tmp_path / "vol.raw"), "400KB")):
        with pytest.raises(ValueError, match=r"first in z-plane 30\)"):
            forward_project_streaming(source, config.geometry, config.grid, memory_bytes=budget, out=str(out), device="cpu")
        assert not os.path.exists(out)
    volume[30, 0, 0] = 0.0
    volume.tofile(tmp_path / "vol.raw")
    stats = {}
    forward_project_streaming(str(tmp_path / "vol.raw"), config.geometry, config.grid, memory_bytes="400KB", out=str(out),
                              device="cpu", stats=stats)
    assert len(stats["plan"]["slabs"]) > 1  # the budget does sweep slabs, so both paths were checked
    assert np.count_nonzero(io.read_raw(out, (24, 16, 20))) == 0  # zero volume, zero line integrals


def test_out_of_memory_on_the_command_line_is_one_line(tmp_path, monkeypatch):
    import cbct.streaming as streaming

    def exhausted(*args, **kwargs):
        with streaming.memory_errors("cuda:0"):
            raise RuntimeError(f"Failed to allocate {8 * 2**30} bytes on device 'cuda:0'")

    monkeypatch.setattr(streaming, "_fdk_stream", exhausted)  # what cbct.fdk(memory=, out=) runs
    cfg = _write_cfg(tmp_path, _scan_folder(tmp_path))
    (tmp_path / "recon.raw").write_bytes(b"old")
    status, _, err = run_cli(["backproject", str(cfg), "-q"])
    assert_clean(status, err, "backproject")
    assert "cuda:0: out of memory allocating 8.0 GiB" in err and "--memory SIZE" in err
    assert (tmp_path / "recon.raw").read_bytes() == b"old"
    def host_exhausted(*args, **kwargs):  # numpy's own message
        raise MemoryError("Unable to allocate 4.00 TiB for an array with shape (1099511627776,) and data type float32")

    monkeypatch.setattr(streaming, "_fdk_stream", host_exhausted)
    status, _, err = run_cli(["backproject", str(cfg), "-q"])
    assert_clean(status, err, "backproject")
    assert "out of memory" in err and (tmp_path / "recon.raw").read_bytes() == b"old"


def test_out_of_memory_hint_names_memory_only_for_commands_that_have_it(tmp_path, monkeypatch):
    """The hint was 'use --memory SIZE where the command has it' for every command."""
    import cbct.streaming as streaming

    def host_exhausted(*args, **kwargs):
        raise MemoryError("Unable to allocate 4.00 TiB")

    monkeypatch.setattr(streaming, "_fdk_stream", host_exhausted)
    cfg = _write_cfg(tmp_path, _scan_folder(tmp_path))
    status, _, err = run_cli(["backproject", str(cfg), "-q"])
    assert status == 2
    assert_clean(status, err, "backproject")
    assert err.strip().endswith("out of memory (Unable to allocate 4.00 TiB); use --memory SIZE to bound the memory used")
    status, _, err = run_cli(["backproject", str(cfg), "-q", "--memory", "1GB"])
    assert status == 2
    assert_clean(status, err, "backproject")
    assert err.strip().endswith("; give a smaller --memory SIZE")
    monkeypatch.setattr(io, "write_volume", host_exhausted)
    status, _, err = run_cli(["phantom", "ball", str(tmp_path / "ball.raw"), "--size", "8", "-q"])
    assert status == 2
    assert_clean(status, err, "phantom")
    assert err.strip() == ("cbct phantom: error: out of memory (Unable to allocate 4.00 TiB); "
                           "use smaller inputs (this command has no --memory option)")
    assert "--memory SIZE" not in err and not (tmp_path / "ball.raw").exists()


def test_forward_plan_budget_error_matches_where_the_projections_go():
    """With out= a file the too-small message said 'returning the projections as an array'."""
    import cbct
    from cbct.streaming import plan_forward

    geometry = cbct.circular_geometry(np.linspace(0, 2 * np.pi, 36, endpoint=False), 500.0, 1000.0, 1.0, (20, 28))
    grid = cbct.VolumeGrid(16, 1.0)
    # 36 views of 20 x 28 float32 = 80640 bytes as an array, on top of 256 KiB + 1 KiB per view
    with pytest.raises(ValueError, match=r"^memory: 97\.7 KiB is too small: returning the projections as an array "
                                         r"needs at least 373\.0 KiB; write the result to a file or give a larger budget$"):
        plan_forward(geometry, grid, memory_bytes=100_000, device="cpu", result_in_memory=True)
    with pytest.raises(ValueError, match=r"^memory: 97\.7 KiB is too small: streaming the projections to out "
                                         r"\(one view at a time\) needs at least 294\.2 KiB; give a larger budget$"):
        plan_forward(geometry, grid, memory_bytes=100_000, device="cpu", result_in_memory=False)


# -- interrupted runs -----------------------------------------------------------------------------
def _env():
    env = dict(os.environ, PYTHONPATH=PACKAGE_ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("CBCT_DEBUG", None)
    return env


def _wait_for(predicate, proc, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    return False


def _slow_scan(folder):
    """A reconstruction that takes a few seconds on one core under a small budget."""
    n_views, nu, nv, size = 180, 128, 96, 128
    lines = _scan_folder(folder)
    (folder / "angles.txt").write_text("".join(f"{a!r}\n" for a in (np.arange(n_views) * 2.0).tolist()))
    np.random.default_rng(0).random((n_views, nv, nu), dtype=np.float32).astype("<f4").tofile(folder / "proj.raw")
    lines.update({"number of projections": str(n_views), "number of detectors x": str(nu),
                  "number of detectors y": str(nv), "volume size": str(size), "isocenter": str(-(size - 1) / 2),
                  "source to isocenter": "400", "isocenter to detector": "200", "output file": "recon.h5"})
    return _write_cfg(folder, lines)


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT], ids=["kill", "term", "int"])
def test_killed_backproject_leaves_the_previous_output(tmp_path, sig):
    cfg = _slow_scan(tmp_path)
    previous = b"the previous reconstruction"
    (tmp_path / "recon.h5").write_bytes(previous)
    env = dict(_env(), CBCT_CPU_THREADS="1")
    # a job started from a background shell inherits SIGINT ignored (and Python then installs no
    # KeyboardInterrupt handler): give the child the default, as a foreground command has
    proc = subprocess.Popen([sys.executable, "-m", "cbct", "backproject", str(cfg), "--memory", "4MB"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=_default_sigint)
    try:
        # the output's temporary file exists from the start of the reconstruction to its end
        started = _wait_for(lambda: any(".recon.h5." in f for f in os.listdir(tmp_path)), proc)
        assert started, proc.communicate(timeout=60)
        time.sleep(0.5)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    expected_status = {signal.SIGKILL: -signal.SIGKILL, signal.SIGTERM: 143, signal.SIGINT: 130}[sig]
    assert proc.returncode == expected_status, (proc.returncode, err)
    assert (tmp_path / "recon.h5").read_bytes() == previous
    leftovers = [f for f in os.listdir(tmp_path) if "cbct-tmp" in f or ".tmp" in f]
    if sig != signal.SIGKILL:  # unwound: temporary files removed, one line saying why
        assert not leftovers, leftovers
        assert err.rstrip("\n").split("\n")[-1] == f"cbct backproject: {'terminated' if sig == signal.SIGTERM else 'interrupted'}"
        assert "Traceback" not in err
    else:  # a kill leaves at most the hidden temporary file, never a partial output
        assert all(f.startswith(".recon.h5.") for f in leftovers), leftovers


def _study(out, *extra, resume=False):
    return [sys.executable, "-m", "cbct", "study", "--size", "24", "--views", "40", "--seeds", "2", "--no-mtf",
            "--device", "cpu", "--out", str(out), "--quiet", *extra] + (["--resume"] if resume else [])


def _partials(out):
    folder = out / "partial"
    if not folder.is_dir():
        return {}
    # finished results only: a kill mid-write leaves atomic_write's hidden ".NAME.cbct-tmp-PID-*.npz"
    return {f: (folder / f).stat().st_mtime_ns for f in os.listdir(folder)
            if f.endswith(".npz") and not f.startswith(".")}


def test_killed_study_keeps_previous_results_and_resumes_from_finished_cases(tmp_path):
    out = tmp_path / "study"
    env = dict(_env(), CBCT_CPU_THREADS="1")
    # a finished study with two cases: its results are "the previous files"
    done = subprocess.run(_study(out, "--cases", "1,2"), capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    previous = {name: (out / name).read_bytes() for name in ("results.json", "results.csv", "report.md")}
    before = _partials(out)

    def written_since(snapshot):
        return {f: t for f, t in _partials(out).items() if snapshot.get(f) != t}

    # a different configuration into the same folder, killed once some cases have finished
    proc = subprocess.Popen(_study(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        def some_finished():
            return len([f for f in written_since(before) if f.startswith("case")]) >= 2

        assert _wait_for(some_finished, proc), proc.communicate(timeout=60)
        proc.kill()
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the study finished before it could be killed"
    for name, content in previous.items():  # never a partial results file
        assert (out / name).read_bytes() == content, name
    json.loads((out / "results.json").read_text())
    finished = written_since(before)
    assert "gold.npz" in finished and len(finished) >= 3
    # --resume reuses exactly those files (untouched) and computes the rest
    resumed = subprocess.run(_study(out, resume=True), capture_output=True, text=True, env=env, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    after = _partials(out)
    assert not [f for f in os.listdir(out / "partial") if f.startswith(".")], "a killed run's temporary file was left"
    for f, mtime in finished.items():
        assert after[f] == mtime, f"{f} was recomputed"
    assert len(after) == 1 + 1 + 5 * 2  # gold, case 1 once, cases 2..6 x 2 seeds
    results = json.loads((out / "results.json").read_text())
    assert [c["case"] for c in results["cases"]] == [1, 2, 3, 4, 5, 6]
    assert results["configuration"]["seeds"] == 2 and results["software"]["warp"]
    # the same inputs and seeds give the same numbers: an uninterrupted run in another folder
    fresh = tmp_path / "fresh"
    again = subprocess.run(_study(fresh, "--cases", "1,2,3"), capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    fresh_results = json.loads((fresh / "results.json").read_text())
    by_case = {c["case"]: c for c in results["cases"]}
    for c in fresh_results["cases"]:
        assert c["vs_gold"] == by_case[c["case"]]["vs_gold"] and c["vs_phantom"] == by_case[c["case"]]["vs_phantom"]

