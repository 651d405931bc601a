"""The package as users install it: every subpackage found, the installed copy under test (not
this tree), name clashes with other distributions refused in one line, the first-run compile
notice and compile-free timings, lazy names in dir(), one version, options that do not apply
refused."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
import time
import tomllib

import pytest

import cbct
import kernels
from cbct.cli import main

TESTS = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(TESTS)
PYPROJECT = os.path.join(REPO, "pyproject.toml")
# where the cbct under test comes from (site-packages when installed, else this tree)
PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(cbct.__file__)))


def _under(path: str, folder: str) -> bool:
    path, folder = os.path.realpath(path), os.path.realpath(folder)
    return os.path.commonpath([path, folder]) == folder


@pytest.mark.skipif(not os.environ.get("CBCT_SOURCE_TREE"),
                    reason="CBCT_SOURCE_TREE unset: .ci/run sets it when testing the installed wheel")
def test_the_installed_package_is_under_test_not_the_source_tree():
    tree = os.environ["CBCT_SOURCE_TREE"]
    for module in (cbct, kernels):
        assert not _under(module.__file__, tree), f"{module.__name__} imported from the source tree {module.__file__}"
    import importlib.metadata

    assert importlib.metadata.version("robotic-cbct") == cbct.__version__


def _package_dirs(top: str) -> set[str]:
    found = set()
    for root in ("cbct", "kernels", "phantoms", "robots", "planning"):
        for folder, dirs, files in os.walk(os.path.join(top, root)):
            dirs[:] = [d for d in dirs if d != "__pycache__"]
            if "__init__.py" in files:
                found.add(os.path.relpath(folder, top).replace(os.sep, "."))
    return found


def test_package_discovery_finds_every_subpackage_and_leaves_benchmarks_out():
    setuptools = pytest.importorskip("setuptools")
    with open(PYPROJECT, "rb") as fh:
        config = tomllib.load(fh)["tool"]["setuptools"]
    assert isinstance(config["packages"], dict), "packages must be found automatically, not listed by hand"
    include = config["packages"]["find"]["include"]
    found = set(setuptools.find_packages(REPO, include=include))
    expected = _package_dirs(REPO)
    assert "cbct.commands" in expected
    assert found == expected
    assert not any(p.split(".")[0] in ("benchmarks", "tests", "examples") for p in found)


def test_version_is_defined_once():
    with open(PYPROJECT, "rb") as fh:
        pyproject = tomllib.load(fh)
    assert "version" not in pyproject["project"] and "version" in pyproject["project"]["dynamic"]
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "cbct.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", cbct.__version__)
    hits = [f for f in ("README.md", "ARCHITECTURE.md") if os.path.exists(os.path.join(REPO, f))
            and f'version = "{cbct.__version__}"' in open(os.path.join(REPO, f), encoding="utf-8").read()]
    assert hits == []


def test_license_file_matches_pyproject():
    with open(PYPROJECT, "rb") as fh:
        pyproject = tomllib.load(fh)
    assert pyproject["project"]["license"] == "BSD-3-Clause" and pyproject["project"]["license-files"] == ["LICENSE"]
    text = open(os.path.join(REPO, "LICENSE"), encoding="utf-8").read()
    assert text.startswith("BSD 3-Clause License")
    assert "Neither the name of the copyright holder" in text  # the third clause


def test_dir_lists_the_lazily_loaded_public_names():
    import planning
    import robots

    for module in (cbct, robots, planning):
        listed = dir(module)
        assert set(module.__all__) <= set(listed), module.__name__
    assert {"fdk", "forward_project", "Projector", "sirt"} <= set(dir(cbct))
    assert "__getattr__" in dir(cbct)  # module globals stay listed too


# -- name clashes with other distributions ----------------------------------------------------------
def _import_cbct(pythonpath: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(pythonpath))
    return subprocess.run([sys.executable, "-c", "import cbct"], capture_output=True, text=True, env=env,
                          timeout=120, cwd=os.path.dirname(pythonpath[0]))


def test_a_foreign_module_named_kernels_is_refused_in_one_line(tmp_path):
    foreign = tmp_path / "other"
    (foreign / "kernels").mkdir(parents=True)
    (foreign / "kernels" / "__init__.py").write_text("'''Another distribution's kernels.'''\n")
    r = _import_cbct([str(foreign), PACKAGE_ROOT])
    assert r.returncode != 0
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError: cbct: 'import kernels' finds ") and str(foreign / "kernels") in last
    assert "virtual environment of its own" in last
    # without it, the same interpreter imports cbct
    assert _import_cbct([PACKAGE_ROOT]).returncode == 0


def test_another_distribution_installed_into_the_same_folder_is_refused(tmp_path):
    site = tmp_path / "site-packages"
    site.mkdir()
    for name in ("cbct", "kernels", "phantoms", "robots", "planning"):
        os.symlink(os.path.join(PACKAGE_ROOT, name), site / name)
    (site / "robotic_cbct-0.1.0.dist-info").mkdir()
    other = site / "kernels-0.3.dist-info"
    other.mkdir()
    (other / "RECORD").write_text("kernels/__init__.py,,\nkernels/conv.py,,\nkernels-0.3.dist-info/RECORD,,\n")
    r = _import_cbct([str(site)])
    assert r.returncode != 0
    last = r.stderr.strip().splitlines()[-1]
    assert "the distribution kernels-0.3 installed its own 'kernels' package into" in last
    other_top = site / "tools-1.0.dist-info"  # a distribution with other names is no clash
    other.rename(other_top)
    (other_top / "RECORD").write_text("tools/__init__.py,,\n")
    assert _import_cbct([str(site)]).returncode == 0


# -- first-run compilation ---------------------------------------------------------------------------
_TINY_MODULE = '''
import warp as wp

@wp.kernel
def add_one(a: wp.array(dtype=wp.float32)):
    i = wp.tid()
    a[i] = a[i] + 1.0
'''


def test_first_run_compile_is_announced_once_and_kept_out_of_timings(tmp_path):
    (tmp_path / "tiny_kernels.py").write_text(_TINY_MODULE)
    script = textwrap.dedent('''
        import time
        from cbct import device
        t0 = time.perf_counter()
        device.preload_kernels(["tiny_kernels"], "cpu")
        wall = time.perf_counter() - t0
        timed = device.seconds_since(t0)
        wall_after = time.perf_counter() - t0  # seconds_since reads the clock between wall and wall_after
        print(wall, wall_after, device.compile_seconds(), timed)
    ''')
    env = dict(os.environ, WARP_CACHE_PATH=str(tmp_path / "cache"),
               PYTHONPATH=os.pathsep.join([str(tmp_path), PACKAGE_ROOT]))
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300,
                           cwd=tmp_path) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr
    first, second = runs
    notice = "cbct: compiling Warp kernels for this machine (first run only"
    assert first.stderr.count(notice) == 1, first.stderr
    assert notice not in second.stderr  # cached: no notice
    wall, wall_after, compiled, timed = (float(v) for v in first.stdout.split())
    assert compiled > 0.05 and compiled <= wall + 1e-6  # a real compile, inside the measured wall time
    # the compile is subtracted exactly: the clock was read between wall and wall_after (no load-dependent slack)
    assert wall - compiled - 1e-6 <= timed <= wall_after - compiled + 1e-6
    wall2, wall_after2, compiled2, timed2 = (float(v) for v in second.stdout.split())
    assert compiled2 == 0.0 and wall2 - 1e-6 <= timed2 <= wall_after2 + 1e-6


def test_seconds_since_subtracts_only_the_overlap_with_compiles(monkeypatch):
    from cbct import device

    now = time.perf_counter()
    # compiles at [now-10, now-8] (before t0), [now-5, now-3] and [now-4, now-2] (overlapping), none after
    monkeypatch.setattr(device, "_compile_intervals", [(now - 10, now - 8), (now - 5, now - 3), (now - 4, now - 2)])
    t0 = now - 6
    elapsed = device.seconds_since(t0)
    wall = time.perf_counter() - t0
    assert elapsed == pytest.approx(wall - 3.0, abs=1e-3)  # [now-5, now-2] merged: 3 s, the one before t0 not counted


# -- options that do not apply are refused ------------------------------------------------------------
@pytest.mark.parametrize("argv, expected", [
    (["calibrate", "--robot", "pa10", "--load", "28kg"], "--load: only the UTR is simulated under loads"),
    (["calibrate", "--seed", "-5"], "--seed: expected a non-negative integer, got -5"),
    (["calibrate", "--poses", "100000000000"], "--poses: expected at most 100000 simulated poses"),
    (["plan", "--random-views", "5", "--degrees"], "--degrees: only used with --configs"),
    (["plan", "--random-views", "5", "--skip-unreachable"], "--skip-unreachable: only used with --views"),
    (["plan", "--random-views", "5", "--method", "nearest", "--time-limit", "2"],
     "--time-limit: not used by --method nearest"),
    (["phantom", "sine", "OUT.raw", "--supersample", "2"], "--supersample: not used by the sine phantom"),
    (["phantom", "ball", "OUT.h5", "--frequencies", "0.5"], "--frequencies: only used by the sine phantom"),
    (["phantom", "ball", "OUT.raw", "--compress"], "--compress: "),
])
def test_options_that_do_not_apply_are_refused(tmp_path, capsys, argv, expected):
    argv = [a.replace("OUT", str(tmp_path / "out")) for a in argv]
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and expected in err, err
    assert os.listdir(tmp_path) == []


def test_calibrate_refuses_simulation_options_with_measurements(tmp_path, capsys):
    csv = tmp_path / "m.csv"
    assert main(["calibrate", "--robot", "utr", "--load", "unloaded", "--poses", "12", "--fit-poses", "8",
                 "--write-measurements", str(csv), "-q"]) == 0
    capsys.readouterr()
    for option, value in (("--poses", "30"), ("--noise-mm", "0.1"), ("--load", "5kg"), ("--fit-poses", "5")):
        assert main(["calibrate", "--measurements", str(csv), option, value]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"cbct calibrate: error: {option}: only used when simulating"), err


def test_plan_costs_reports_the_random_order_like_table_4_4(tmp_path, capsys):
    import numpy as np

    rng = np.random.default_rng(1)
    points = rng.uniform(0, 10, (7, 2))
    costs = np.linalg.norm(points[:, None] - points[None], axis=-1)
    path = tmp_path / "c.csv"
    np.savetxt(path, costs, delimiter=",")
    assert main(["plan", "--costs", str(path), "--seed", "4", "--json"]) == 0
    import json

    out = json.loads(capsys.readouterr().out)
    order = np.random.default_rng(4).permutation(7)
    assert out["random_order_cost"] == pytest.approx(sum(costs[order[k], order[(k + 1) % 7]] for k in range(7)))
    assert out["given_order_cost"] == pytest.approx(sum(costs[k, (k + 1) % 7] for k in range(7)))
    assert out["cost"] <= min(out["random_order_cost"], out["given_order_cost"]) + 1e-9
