"""Hostile input and crashes: each defect found by a hostile sweep is refused or
handled, and the general rules behind them hold -- integers reaching a kernel are range-checked,
requests that cannot fit are refused up front, outputs and sidecars are one atomic unit, stale
temporaries of killed runs are removed, damaged files give a ValueError naming the file.

Sizes are tiny; nothing here asserts a timing.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest



from _helpers import run_cli  # noqa: E402


def one_error_line(result, command):
    """``result`` (status, stdout, stderr) is exit status 2 with exactly one
    ``cbct COMMAND: error:`` line on stderr; returns the message."""
    status, _, err = result
    assert status == 2, (status, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cbct {command}: error: "), err
    assert "Traceback" not in err
    return lines[0][len(f"cbct {command}: error: "):]


# -- the study: --size 1, --cases 1,1, huge --views, damaged partial/ files (items 4, 6, 7, 8) -----
def test_study_refuses_degenerate_sizes_repeated_cases_and_huge_requests_before_any_work(tmp_path):
    from cbct.study import StudyConfig, check_memory, memory_estimate

    out = tmp_path / "out"
    for argv, option in ((["--size", "1"], "--size"), (["--cases", "1,1"], "--cases"),
                         (["--size", "16", "--views", "1000000000"], "--views")):
        message = one_error_line(run_cli(["study", *argv, "--out", str(out), "-q"]), "study")
        assert message.startswith(option + ": "), message
        assert not out.exists()  # nothing written, no partial/gold.npz
    with pytest.raises(ValueError, match="^size: expected at least 8"):
        StudyConfig(size=1)
    with pytest.raises(ValueError, match=r"^cases: case number\(s\) \[2\] given more than once"):
        StudyConfig(cases=(1, 2, 2))
    # the estimate is a lower bound made of the projections' float32 copies: check it by hand
    config = StudyConfig(size=16, views=10, detector=(20, 30))  # (nv, nu): 20 rows of 30 columns
    assert memory_estimate(config) >= 3 * 10 * 30 * 20 * 4 + 5 * 16**3 * 4
    check_memory(config, available=memory_estimate(config))  # fits exactly: accepted
    with pytest.raises(ValueError, match=r"^views: 10 views of 30 x 20 pixels, .* more than the 1\.0 KiB available; use fewer"):
        check_memory(config, available=1024)


def test_study_resume_recomputes_damaged_partial_files(tmp_path):
    """Empty, truncated, bit-flipped and crafted (right fingerprint, wrong content) partial
    files are recomputed on --resume; the results equal those of the undamaged run."""
    from cbct.study import _fingerprint, StudyConfig

    out = tmp_path / "out"
    argv = ["study", "--size", "8", "--views", "8", "--seeds", "1", "--cases", "1,2,3", "--no-mtf", "--device", "cpu",
            "--out", str(out), "-q"]
    assert run_cli(argv)[0] == 0
    first = json.loads((out / "results.json").read_text())
    partial = out / "partial"
    names = sorted(p.name for p in partial.iterdir())
    assert names == ["case1_seed0.npz", "case2_seed0.npz", "case3_seed0.npz", "gold.npz"]
    (partial / "gold.npz").write_bytes(b"")  # EOFError from numpy
    data = (partial / "case1_seed0.npz").read_bytes()
    (partial / "case1_seed0.npz").write_bytes(data[: len(data) // 2])  # zipfile.BadZipFile
    data = bytearray((partial / "case2_seed0.npz").read_bytes())
    data[len(data) // 3] ^= 0xFF  # a bit flip inside the stored arrays (CRC error or wrong values)
    (partial / "case2_seed0.npz").write_bytes(bytes(data))
    config = StudyConfig(size=8, views=8, seeds=1, cases=(1, 2, 3), mtf=False, device="cpu")
    with open(partial / "case3_seed0.npz", "wb") as f:  # the right fingerprint, no record: was a bare KeyError
        np.savez(f, fingerprint=np.array(_fingerprint(config)), centre=np.zeros((8, 8), np.float32))
    status, _, err = run_cli([*argv, "--resume"])
    assert status == 0, err
    second = json.loads((out / "results.json").read_text())
    for a, b in zip(first["cases"], second["cases"]):
        assert a["case"] == b["case"]
        for ref in ("vs_gold", "vs_phantom"):
            for key in ("r", "rms", "relative_error_percent"):
                assert b[ref][key]["mean"] == pytest.approx(a[ref][key]["mean"], rel=1e-6, abs=1e-9), (a["case"], ref, key)
    # the damaged files were replaced by good ones
    with np.load(partial / "case3_seed0.npz") as data:
        assert "record" in data.files


# -- item 1: damaged TIFF (and HDF5) inputs are ValueErrors naming the file ----------------------
def _tiny_tiff(path, compression=None):
    from cbct import VolumeGrid, io

    volume = np.arange(4 * 5 * 6, dtype=np.float32).reshape(4, 5, 6)
    io.write_volume(path, volume, VolumeGrid((4, 5, 6), 1.0), compression=compression)
    return volume


def _damage_second_page(data: bytearray, tag: int, value: int) -> bytearray:
    """Set ``tag``'s (SHORT or LONG) value in the second page's directory of a little-endian TIFF."""
    ifd = int.from_bytes(data[4:8], "little")
    n = int.from_bytes(data[ifd:ifd + 2], "little")
    ifd = int.from_bytes(data[ifd + 2 + 12 * n:ifd + 6 + 12 * n], "little")
    for k in range(int.from_bytes(data[ifd:ifd + 2], "little")):
        entry = ifd + 2 + 12 * k
        if int.from_bytes(data[entry:entry + 2], "little") == tag:
            data[entry + 8:entry + 10] = value.to_bytes(2, "little")
            return data
    raise AssertionError(f"no tag {tag}")


# each damage gave the traceback (or another non-ValueError) from Pillow
DAMAGES = {"truncated": lambda d: d[: len(d) // 2], "header": lambda d: d[:8],
           "pixel-mode": lambda d: _damage_second_page(d, 262, 77),  # SyntaxError: unknown pixel mode
           "width": lambda d: _damage_second_page(d, 256, 0),  # ValueError without the file name
           "strip-offset": lambda d: _damage_second_page(d, 273, 60000)}  # OSError: image file is truncated


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_damaged_tiff_is_a_value_error_naming_the_file(tmp_path, damage):
    from cbct import io

    path = tmp_path / "v.tif"
    volume = _tiny_tiff(path)
    data = DAMAGES[damage](bytearray(path.read_bytes()))
    bad = tmp_path / "bad.tif"
    bad.write_bytes(bytes(data))
    raised = 0
    for read in (io.read_volume, io.read_projections, io.volume_file_shape, io.projections_file_shape,
                 lambda p: io.open_volume_reader(p).read(0, 4), io.projections_file_geometry):
        try:
            result = read(str(bad))
        except ValueError as exc:
            assert str(bad) in str(exc) and "\n" not in str(exc), exc
            raised += 1
        else:  # where the reader noticed nothing, what it returns is right
            if isinstance(result, tuple) and isinstance(result[0], np.ndarray):
                assert np.array_equal(result[0], volume)
            elif isinstance(result, np.ndarray):
                assert np.array_equal(result, volume)
            elif isinstance(result, tuple):
                assert result == volume.shape
    assert raised >= 2, raised  # at least the two readers of the pixels
    # the command line: one line naming the file, exit status 2
    (tmp_path / "angles.txt").write_text("0\n90\n180\n270\n")
    cfg = tmp_path / "scan.cfg"
    cfg.write_text(_config_text(volume="bad.tif", output="out.raw", n_views=4, size=6, nu=6, nv=5))
    message = one_error_line(run_cli(["backproject", str(cfg), "-q"]), "backproject")
    assert str(bad) in message, message


def _config_text(*, volume, output, n_views, size, nu=5, nv=6, angles="angles.txt", extra=""):
    return ("input file volume: {v}\ninput file angles: {a}\noutput file: {o}\nnumber of projections: {n}\n"
            "voxel size (isotropic): 1\nisocenter: {iso}\ndetector element size x (mm): 1\n"
            "detector element size y (mm): 1\nnumber of detectors x: {nu}\nnumber of detectors y: {nv}\n"
            "source to isocenter: 100\nisocenter to detector: 50\nvolume size: {s}\ndevice: cpu\n{extra}").format(
        v=volume, a=angles, o=output, n=n_views, iso=-(size - 1) / 2, nu=nu, nv=nv, s=size, extra=extra)


# -- items 3 and 8: step counts, voxel sizes and other numbers the kernels cannot take -----------
def test_ray_step_counts_are_range_checked_before_any_kernel(tmp_path):
    from cbct import VolumeGrid, circular_geometry, forward_project
    from cbct.limits import max_ray_steps
    from cbct.projectors import _ray_sampling

    grid = VolumeGrid((6, 6, 6), 1.0)
    geometry = circular_geometry(np.linspace(0, 3, 2), 100.0, 150.0, 1.0, (4, 5))
    volume = np.ones(grid.shape, np.float32)
    cap = max_ray_steps(grid.shape)
    assert cap == 6 * 1024  # 1024 a voxel of the longest side, at least 4096, at most 2**24
    assert max_ray_steps((2, 3)) == 4096 and max_ray_steps((512,)) == 512 * 1024 and max_ray_steps((10**6,)) == 2**24
    assert _ray_sampling("raymarch", cap, None, grid) == (cap, 0.0)
    for method in ("raymarch", "joseph"):
        for steps in (cap + 1, 4294967360, 10**12):  # 4294967360 = 2**32 + 64 ran 64 steps; 10**12 gave -0.0
            with pytest.raises(ValueError, match=rf"^n_steps: expected at most {cap} steps per ray"):
                forward_project(volume, geometry, grid, method=method, n_steps=steps, device="cpu")
    diagonal = np.sqrt(3) * 6
    assert _ray_sampling("raymarch", None, diagonal / cap, grid)[1] == pytest.approx(diagonal / cap)
    with pytest.raises(ValueError, match=r"^step_mm: expected at least 0\.00169 mm"):  # 1e-12 took one step a ray
        forward_project(volume, geometry, grid, method="raymarch", step_mm=1e-12, device="cpu")
    # the command line names the options
    (tmp_path / "angles.txt").write_text("0\n90\n")
    np.zeros((2, 6, 5), "<f4").tofile(tmp_path / "proj.raw")
    volume.astype("<f4").tofile(tmp_path / "vol.raw")
    cfg = tmp_path / "scan.cfg"
    cfg.write_text(_config_text(volume="proj.raw", output="out.raw", n_views=2, size=6))
    for options, option in ((["--method", "raymarch", "--steps", "1000000000000"], "--steps"),
                            (["--method", "joseph", "--steps", "1000000000"], "--steps"),
                            (["--method", "raymarch", "--step-mm", "1e-12"], "--step-mm")):
        message = one_error_line(run_cli(["project", str(cfg), str(tmp_path / "vol.raw"), "-o", str(tmp_path / "p.raw"),
                                          *options, "-q"]), "project")
        assert message.startswith(option + ": expected at"), message
    assert not (tmp_path / "p.raw").exists()


def test_degenerate_grids_and_options_are_refused_naming_the_option(tmp_path):
    from cbct import Geometry, VolumeGrid
    from cbct.geometry import MAX_PLANE_ELEMENTS

    with pytest.raises(ValueError, match="^voxel_size_mm: expected sizes from 1e-06 to 1e"):
        VolumeGrid((8, 8, 8), 1e-320)  # was accepted: an all-zero volume
    with pytest.raises(ValueError, match="^grid shape: expected at most"):
        VolumeGrid((1, 8193, 8192), 1.0)
    VolumeGrid((1, 8192, 8192), 1.0)
    with pytest.raises(ValueError, match="^detector shape: expected at most"):
        Geometry(np.zeros((1, 3)), np.ones((1, 3)), [[1, 0, 0]], [[0, 1, 0]], (MAX_PLANE_ELEMENTS, 2))
    out = str(tmp_path / "ph.raw")
    for options, option in ((["--voxel-size", "1e-320"], "--voxel-size"), (["--supersample", "100"], "--supersample")):
        message = one_error_line(run_cli(["phantom", "ball", out, "--size", "8", *options, "-q"]), "phantom")
        assert message.startswith(option + ": "), message
    message = one_error_line(run_cli(["study", "--voxel-size", "1e-320", "--out", str(tmp_path / "s"), "-q"]), "study")
    assert message.startswith("--voxel-size: "), message
    # --memory too small: the planner's "memory:" is the option the user typed
    (tmp_path / "angles.txt").write_text("0\n90\n")
    np.zeros((2, 6, 5), "<f4").tofile(tmp_path / "proj.raw")
    cfg = tmp_path / "scan.cfg"
    cfg.write_text(_config_text(volume="proj.raw", output="out.raw", n_views=2, size=6))
    message = one_error_line(run_cli(["backproject", str(cfg), "--memory", "100", "-q"]), "backproject")
    assert message.startswith("--memory: 100 B is too small"), message
    assert not (tmp_path / "out.raw").exists()


# -- item 7: messages that name the file; byte-order marks -----------------------------------------
def test_text_inputs_with_a_byte_order_mark_or_bad_bytes(tmp_path):
    from cbct.config import load_config
    from cbct.study import load_config as load_study
    from robots.calibration import read_measurements_csv, robot_chain, write_measurements_csv

    (tmp_path / "angles.txt").write_bytes(b"\xef\xbb\xbf0\n90\n")
    np.zeros((2, 6, 5), "<f4").tofile(tmp_path / "proj.raw")
    text = _config_text(volume="proj.raw", output="out.raw", n_views=2, size=6)
    (tmp_path / "plain.cfg").write_text(text)
    (tmp_path / "bom.cfg").write_bytes(b"\xef\xbb\xbf" + text.encode())
    plain, bom = load_config(tmp_path / "plain.cfg"), load_config(tmp_path / "bom.cfg")
    assert bom.grid == plain.grid and np.array_equal(bom.geometry.source, plain.geometry.source)
    (tmp_path / "s.toml").write_bytes(b"\xef\xbb\xbf[study]\nsize = 24\n")
    assert load_study(str(tmp_path / "s.toml")).size == 24
    chain = robot_chain("utr")
    q = np.zeros((3, chain.n_joints))
    csv_path = tmp_path / "m.csv"
    write_measurements_csv(csv_path, chain, q, np.ones((3, 3)))
    good = read_measurements_csv(csv_path, chain)
    csv_path.write_bytes(b"\xef\xbb\xbf" + csv_path.read_bytes())  # spreadsheet export
    assert all(np.array_equal(a, b) for a, b in zip(read_measurements_csv(csv_path, chain), good))
    csv_path.write_bytes(csv_path.read_bytes() + b"\xff\xfe,1\n")
    with pytest.raises(ValueError, match=rf"^{csv_path}: not a UTF-8 text CSV file"):
        read_measurements_csv(csv_path, chain)


# -- item 2: a raw output and its sidecar are one unit, checked against the inputs first -----------
def _scan(tmp_path, *, angles="angles.txt", output="out.raw"):
    (tmp_path / angles).write_text("0\n90\n180\n270\n")
    np.zeros((4, 6, 5), "<f4").tofile(tmp_path / "proj.raw")
    cfg = tmp_path / "scan.cfg"
    cfg.write_text(_config_text(volume="proj.raw", output=output, n_views=4, size=6, angles=angles))
    return cfg


def test_raw_output_and_sidecar_are_checked_before_the_run_and_committed_together(tmp_path, monkeypatch):
    from cbct import VolumeGrid, io

    previous = b"the previous reconstruction"
    # the sidecar path is a folder: refused before the run, the old raw file untouched
    cfg = _scan(tmp_path)
    (tmp_path / "out.raw").write_bytes(previous)
    (tmp_path / "out.raw.json").mkdir()
    message = one_error_line(run_cli(["backproject", str(cfg), "-q"]), "backproject")
    assert "out.raw.json" in message and "folder" in message, message
    assert (tmp_path / "out.raw").read_bytes() == previous
    (tmp_path / "out.raw.json").rmdir()
    # the sidecar path is one of the inputs (the angles file): refused, the input untouched
    cfg = _scan(tmp_path, angles="out.raw.json")
    message = one_error_line(run_cli(["backproject", str(cfg), "-q"]), "backproject")
    assert "sidecar" in message and "also an input file" in message, message
    assert (tmp_path / "out.raw.json").read_text() == "0\n90\n180\n270\n"
    assert (tmp_path / "out.raw").read_bytes() == previous
    # a run that succeeds writes both, and the sidecar describes the raw file (a round trip)
    cfg = _scan(tmp_path)
    assert run_cli(["backproject", str(cfg), "-q"])[0] == 0
    volume, grid = io.read_volume(tmp_path / "out.raw")
    assert grid == VolumeGrid((6, 6, 6), 1.0) and volume.shape == (6, 6, 6)
    # the old sidecar cannot be replaced (an immutable file: unlink refused): nothing changes
    before = (tmp_path / "out.raw").read_bytes(), (tmp_path / "out.raw.json").read_bytes()
    import cbct.atomic

    real_unlink = os.unlink

    def immutable(path, *a, **k):
        if os.fspath(path).endswith("out.raw.json"):
            raise PermissionError(1, "Operation not permitted", os.fspath(path))
        return real_unlink(path, *a, **k)

    monkeypatch.setattr(cbct.atomic.os, "unlink", immutable)
    other = io.read_volume(tmp_path / "out.raw")[0] + 1
    with pytest.raises(PermissionError):
        io.write_volume(tmp_path / "out.raw", other, VolumeGrid((6, 6, 6), 2.0), attrs={"note": "other settings"})
    monkeypatch.undo()
    assert ((tmp_path / "out.raw").read_bytes(), (tmp_path / "out.raw.json").read_bytes()) == before
    assert not [f for f in os.listdir(tmp_path) if "cbct-tmp" in f]
    # a raw file rewritten without a sidecar drops the old one, which would describe other data
    io.write_raw(tmp_path / "out.raw", other)
    assert not (tmp_path / "out.raw.json").exists()
    with pytest.raises(ValueError, match="needs its grid"):
        io.read_volume(tmp_path / "out.raw")


# -- item 5: temporaries of killed runs carry a recognisable name and go with the next write -------
_KILLED_WRITER = """
import sys, time, numpy as np
from cbct import VolumeGrid, io
with io.volume_writer(sys.argv[1], VolumeGrid((8, 16, 16), 1.0), attrs={"a": 1}) as out:
    out.write(0, np.ones((4, 16, 16), np.float32))
    print("writing", flush=True)
    time.sleep(60)
"""


@pytest.mark.parametrize("name", ["v.raw", "v.tif", "v.h5"])
def test_temporaries_of_a_killed_writer_are_removed_by_the_next_run(tmp_path, name):
    import signal
    import subprocess
    import sys

    from cbct import VolumeGrid, io

    # the child imports the package this test imported (the tree or the installed one)
    package_root = os.path.dirname(os.path.dirname(os.path.abspath(io.__file__)))
    target = tmp_path / name
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(target)], stdout=subprocess.PIPE, text=True,
                            cwd=str(tmp_path), env=dict(os.environ, PYTHONPATH=package_root))
    try:
        assert proc.stdout.readline().strip() == "writing"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    left = sorted(os.listdir(tmp_path))
    assert left and all(f.startswith(f".{name}") and f".cbct-tmp-{proc.pid}-" in f for f in left), left
    assert not target.exists()
    # a temporary of a live writer of the same output (this process) is not touched
    live = tmp_path / f".{name}.cbct-tmp-{os.getpid()}-live{os.path.splitext(name)[1]}"
    live.write_bytes(b"x")
    volume = np.arange(8 * 16 * 16, dtype=np.float32).reshape(8, 16, 16)
    io.write_volume(target, volume, VolumeGrid((8, 16, 16), 1.0), attrs={"a": 2})
    assert np.array_equal(io.read_volume(target)[0], volume)
    assert sorted(os.listdir(tmp_path)) == sorted([name, live.name] + ([name + ".json"] if name.endswith(".raw") else []))


# -- the property: generated damage gives a ValueError naming the file, or a read of the right kind -
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

DAMAGE_SETTINGS = settings(
    max_examples=int(os.environ.get("CBCT_FUZZ_EXAMPLES", "60")), deadline=None,
    derandomize=os.environ.get("CBCT_FUZZ_RANDOM", "") in ("", "0"),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture], database=None)

_VOLUME = np.linspace(-1, 2, 3 * 4 * 5, dtype=np.float32).reshape(3, 4, 5)


def _good_files(folder) -> dict:
    """One valid file of each kind the package reads, written by the package itself:
    name -> (bytes, kind)."""
    from cbct import VolumeGrid, circular_geometry, io
    from robots.calibration import robot_chain, write_measurements_csv

    grid = VolumeGrid(_VOLUME.shape, 1.0)
    geometry = circular_geometry(np.deg2rad([0.0, 90.0, 180.0]), 100.0, 150.0, 1.0, (4, 5))
    io.write_volume(folder / "v.raw", _VOLUME, grid, attrs={"a": 1})
    io.write_volume(folder / "v.h5", _VOLUME, grid, attrs={"a": 1})
    io.write_volume(folder / "v.tif", _VOLUME, grid)
    io.write_volume(folder / "vz.tif", _VOLUME, grid, compression=True)
    io.write_projections(folder / "p.h5", _VOLUME, geometry, attrs={"a": 1})
    io.write_projections(folder / "p.tif", _VOLUME, geometry)
    io.write_angles(folder / "a.txt", [0.0, 90.0, 180.0])
    io.write_poses(folder / "poses.txt", geometry)
    (folder / "scan.cfg").write_text(_config_text(volume="p.h5", output="out.h5", n_views=3, size=5, nu=5, nv=4,
                                                  angles="a.txt"))
    (folder / "s.toml").write_text('[study]\nsize = 16\nviews = 30\n\n[[case]]\nnumber = 9\nname = "x"\n'
                                   "position_um = 100\norientation_deg = 0.1\n")
    chain = robot_chain("utr")
    write_measurements_csv(folder / "m.csv", chain, np.zeros((3, chain.n_joints)), np.ones((3, 3)))
    from planning.imaging import PLAN_FORMAT

    eye = np.eye(4).tolist()
    (folder / "plan.json").write_text(json.dumps({
        "format": PLAN_FORMAT, "order": [1, 0], "source_poses_mm": [eye, eye], "detector_poses_mm": [eye, eye],
        "q_utr": [[0.0] * 5] * 2, "q_pa10": [[0.0] * 6] * 2, "move_times_s": [1.5, 1.5], "total_time_s": 3.0}))
    names = NAMES
    return {n: (folder / n).read_bytes() for n in names}


def _read(folder, name):
    """Every reader of the file ``name``; returns what they read (for the caller's checks)."""
    from cbct import io
    from cbct.config import load_config
    from cbct.study import load_config as load_study
    from robots.calibration import read_measurements_csv, robot_chain

    path = str(folder / name)
    if name in ("v.raw", "v.raw.json"):
        with io.open_volume_reader(str(folder / "v.raw")) as reader:
            return [io.read_volume(str(folder / "v.raw"))[0], reader.read(0, reader.shape[0])]
    if name.startswith("v"):
        with io.open_volume_reader(path) as reader:
            block = reader.read(0, reader.shape[0])
        return [io.read_volume(path)[0], block, io.volume_file_shape(path)]
    if name.startswith("p."):
        with io.open_projections_reader(path) as reader:
            block = reader.read(0, reader.shape[0])
        return [io.read_projections(path)[0], block, io.projections_file_shape(path), io.projections_file_geometry(path)]
    if name == "a.txt":
        return [io.read_angles(path)]
    if name == "poses.txt":
        return [io.read_poses(path, (4, 5))]
    if name == "scan.cfg":
        return [load_config(path)]
    if name == "s.toml":
        return [load_study(path)]
    if name == "plan.json":
        from cbct.planfile import read_plan

        return [read_plan(path)]
    return [read_measurements_csv(path, robot_chain("utr"))]


def _damage(data: bytes, how: str, where: float, bits: int, extra: bytes) -> bytes:
    k = int(where * len(data)) % max(1, len(data))
    if how == "truncate":
        return data[:k]
    if how == "flip":
        b = bytearray(data)
        for j in range(3):  # up to three bits near each other
            if bits >> j & 1:
                b[(k + 7 * j) % len(b)] ^= 1 << ((bits >> 3) + j) % 8
        return bytes(b)
    if how == "grow":  # wrong size: bytes added in the middle
        return data[:k] + extra + data[k:]
    if how == "utf16":  # wrong encoding of a text file (binary files: garbage)
        return data.decode("latin-1").encode("utf-16")
    if how == "latin1":  # non-UTF-8 bytes in a text file
        return data[:k] + b"\xe9\xff" + data[k:]
    raise AssertionError(how)


NAMES = ["v.raw", "v.raw.json", "v.h5", "v.tif", "vz.tif", "p.h5", "p.tif", "a.txt", "poses.txt", "scan.cfg", "s.toml",
         "m.csv", "plan.json"]


@pytest.fixture(scope="module")
def good_files(tmp_path_factory):
    return _good_files(tmp_path_factory.mktemp("good"))


@DAMAGE_SETTINGS
@given(name=st.sampled_from(NAMES), how=st.sampled_from(["truncate", "flip", "flip", "grow", "utf16", "latin1"]),
       where=st.floats(0, 1), bits=st.integers(0, 63), extra=st.binary(min_size=1, max_size=16))
def test_damaged_files_give_a_value_error_naming_the_file_or_a_read_of_the_right_kind(
        tmp_path_factory, good_files, name, how, where, bits, extra):
    from cbct import Geometry
    from cbct.config import BackprojectorConfig
    from cbct.study import StudyConfig
    from planning.imaging import ImagingPlan

    folder = tmp_path_factory.mktemp("damaged")
    for n, (data) in good_files.items():
        (folder / n).write_bytes(data)
    (folder / name).write_bytes(_damage(good_files[name], how, where, bits, extra))
    damaged = str(folder / ("v.raw" if name == "v.raw.json" else name))
    try:
        results = _read(folder, name)
    except ValueError as exc:
        text = str(exc)
        assert "\n" not in text and text, repr(text)
        assert damaged in text or (name == "v.raw.json" and str(folder / name) in text), text
        return
    # read without complaint: what came back is of the right kind and consistent with itself
    # (a flipped bit among the samples is a different valid file: these formats carry no checksum)
    for r in results:
        if isinstance(r, np.ndarray) and r.ndim == 3:
            assert r.dtype == np.float32 and r.size > 0
        elif isinstance(r, tuple) and all(isinstance(x, int) for x in r):
            assert len(r) == 3 and min(r) > 0
        elif isinstance(r, np.ndarray):  # angles
            assert r.ndim == 1 and r.size > 0 and np.all(np.isfinite(r))
        else:
            assert r is None or isinstance(r, (Geometry, BackprojectorConfig, StudyConfig, ImagingPlan, tuple)), type(r)
    arrays = [r for r in results if isinstance(r, np.ndarray) and r.ndim == 3]
    assert all(a.shape == arrays[0].shape for a in arrays)  # every reader of the file saw the same stack
    if how == "grow" and name == "v.raw":
        raise AssertionError("a raw file of the wrong size was read")


# -- item 4: requests too big for the memory or the disk are refused up front, in one line ----------
def test_huge_requests_are_refused_before_any_work(tmp_path, monkeypatch):
    import cbct.limits

    # 'volume size: 100000' (was "[Errno 27] File too large"): more than a kernel can index, naming the line
    (tmp_path / "angles.txt").write_text("0\n90\n180\n270\n")
    np.zeros((4, 6, 5), "<f4").tofile(tmp_path / "proj.raw")
    cfg = tmp_path / "scan.cfg"
    text = _config_text(volume="proj.raw", output="out.raw", n_views=4, size=6)
    cfg.write_text(text.replace("volume size: 6", "volume size: 100000"))
    message = one_error_line(run_cli(["backproject", str(cfg), "-q"]), "backproject")
    assert message.startswith(f"{cfg} line 13: 'volume size': expected at most"), message
    # a volume larger than the free disk (made up: 1 KiB free): a 12^3 volume (6.8 KiB), before any work
    from cbct import io

    monkeypatch.setattr(cbct.limits, "free_disk_bytes", lambda path: 1024)
    cfg.write_text(text.replace("volume size: 6", "volume size: 12").replace("isocenter: -2.5", "isocenter: -5.5"))
    message = one_error_line(run_cli(["backproject", str(cfg), "-q"]), "backproject")
    assert message == (f"{tmp_path / 'out.raw'}: the output needs 6.8 KiB but {tmp_path} has only 1.0 KiB free; "
                       "free some space, write elsewhere or make the output smaller"), message
    # a 6^3 volume (864 B) fits, 8^3 not
    io.check_output_space(tmp_path / "a.raw", (6, 6, 6))
    with pytest.raises(ValueError, match=r"a\.raw: the output needs 2\.0 KiB but .* has only 1\.0 KiB free"):
        io.check_output_space(tmp_path / "a.raw", (8, 8, 8))
    with pytest.raises(ValueError, match=r"a\.tif: the output needs 1\.7 KiB"):  # a TIFF is staged: twice
        io.check_output_space(tmp_path / "a.tif", (6, 6, 6))
    io.check_output_space(tmp_path / "a.h5", (8, 8, 8), compression=True)  # compressed size unknown: not checked
    monkeypatch.undo()
    # memory (made up: 1 GiB available): the phantom's volume, the planner's move-time matrix
    monkeypatch.setattr(cbct.limits, "host_memory_available", lambda: 1 << 30)
    message = one_error_line(run_cli(["phantom", "ball", str(tmp_path / "b.raw"), "--size", "1000", "-q"]), "phantom")
    assert message == ("--size: the 1000 x 1000 x 1000 float32 voxels need at least 3.7 GiB of memory, more than the "
                       "1.0 GiB available; give a smaller --size"), message
    message = one_error_line(run_cli(["plan", "--random-views", "100000"]), "plan")  # was 17 GB and growing
    assert message.startswith("--random-views: 100000 joint configurations (a 100000 x 100000 move-time matrix) need "
                              "at least 521.5 GiB of memory, more than the 1.0 GiB available; plan fewer views"), message
    assert sorted(os.listdir(tmp_path)) == ["angles.txt", "proj.raw", "scan.cfg"]


def test_study_and_plan_messages_name_the_case_or_option(tmp_path, monkeypatch):
    import cbct.limits
    from cbct.study.run import _metrics

    flat = np.ones((3, 4, 4), np.float32)
    mask = np.ones_like(flat, dtype=bool)
    with pytest.raises(ValueError, match=r"^case 6, seed 2 vs the gold standard: f: is constant .*use more --views"):
        _metrics(flat, flat + np.arange(4, dtype=np.float32), mask[1], mask, "case 6, seed 2 vs the gold standard")
    monkeypatch.setattr(cbct.limits, "host_memory_available", lambda: 1 << 30)
    message = one_error_line(run_cli(["study", "--size", "8", "--seeds", "100000000000", "--out", str(tmp_path / "s"),
                                      "-q"]), "study")  # was: a list of 6e11 tasks built in memory
    assert message.startswith("--seeds: 360 views of ") and "600000000000 case x seed results" in message, message
    assert not (tmp_path / "s").exists()
    message = one_error_line(run_cli(["plan", "--random-views", "5", "--seed", "-1"]), "plan")
    assert message == "--seed: expected a non-negative integer, got -1"
