"""Out-of-core FDK and projection (cbct.streaming), provenance and reproducibility.

Truths used: the in-memory ``cbct.fdk`` and ``cbct.forward_project`` (the streaming paths must
give the same float32 bit patterns on the CPU for every memory budget), Python's
``tracemalloc`` for the host allocations the budget must bound, hand-made NaN positions, and
the files' own bytes for the command line.
"""

from __future__ import annotations

import json
import os
import tracemalloc

import numpy as np
import pytest

import cbct
from cbct import io
from cbct.cli import main
from cbct.device import cuda_available
from cbct.geometry import Geometry, VolumeGrid, circular_geometry
from cbct.streaming import (
    DeviceMemoryError,
    NonFiniteProjectionsError,
    fdk_streaming,
    forward_project_streaming,
    memory_errors,
    parse_memory,
    plan_fdk,
)

from _helpers import write_circular_scan


def bits(a):
    a = np.ascontiguousarray(a, dtype=np.float32)
    return a.view(np.uint32)


def jittered_circle(n_views, shape, rng, sid=90.0, sdd=150.0, pitch=(0.9, 1.1)):
    """A circular scan with every pose perturbed (source up to 2 mm, detector tilts), so rays
    go up and down through the slabs at many slopes."""
    g = circular_geometry(np.linspace(0, 2 * np.pi, n_views, endpoint=False) + 0.05, sid, sdd, pitch, shape)
    return Geometry(g.source + rng.uniform(-2, 2, g.source.shape), g.detector + rng.uniform(-2, 2, g.detector.shape),
                    g.u + rng.uniform(-0.02, 0.02, g.u.shape), g.v + rng.uniform(-0.02, 0.02, g.v.shape), shape)


RNG = np.random.default_rng(20240611)
GEOMETRY = jittered_circle(36, (20, 28), RNG)
# nz not a multiple of the kernels' column length, off-centre, anisotropic voxels
GRID = VolumeGrid((70, 20, 22), (0.9, 1.0, 0.8), origin_mm=(-9.0, -9.5, -27.0))
PROJECTIONS = RNG.random((GEOMETRY.n_views, *GEOMETRY.shape), dtype=np.float32)


@pytest.fixture(scope="module")
def reference():
    return {k: cbct.fdk(PROJECTIONS, GEOMETRY, GRID, device="cpu", backprojector=k)
            for k in ("columns", "voxel", "texture", "half")}


def _warm_up():
    # imports, kernel loads and FFT plans allocate once; keep them out of the measured peaks
    fdk_streaming(PROJECTIONS, GEOMETRY, VolumeGrid(8, 1.0), memory_bytes="4MB", out=lambda z, s: None, device="cpu")


# -- FDK ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel, budget", [("columns", 400_000), ("voxel", 350_000), ("texture", 360_000),
                                            ("half", 360_000)])
def test_fdk_streaming_with_a_tiny_budget_is_bit_identical_to_the_in_memory_fdk(tmp_path, reference, kernel, budget):
    # the budgets force: filtered views on disk, several slabs, several chunks of each kind
    _warm_up()
    raw = tmp_path / "proj.raw"
    PROJECTIONS.astype("<f4").tofile(raw)
    pieces = {}
    stats = {}
    tracemalloc.start()
    fdk_streaming(str(raw), GEOMETRY, GRID, memory_bytes=budget, out=lambda z, slab: pieces.__setitem__(z, slab.copy()),
                  device="cpu", backprojector=kernel, stats=stats, spill_dir=str(tmp_path))
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    plan = stats["plan"]
    assert plan["store"] == "disk" and len(plan["slabs"]) >= 3
    assert plan["filter_chunk"] < GEOMETRY.n_views and plan["backprojection_chunk"] < GEOMETRY.n_views
    starts = sorted(pieces)
    from cbct.fdk import _slab_alignment

    assert starts == [s for s, _ in plan["slabs"]] and all(s % _slab_alignment(kernel, "cpu") == 0 for s in starts)
    volume = np.concatenate([pieces[s] for s in starts])
    assert np.array_equal(bits(volume), bits(reference[kernel]))
    # the booked peak respects the budget, and so do numpy's real allocations plus Warp's slab
    # and the kernel's copy of a chunk (texture, or the float16 quads of "half")
    assert stats["peak_host_bytes"] <= budget
    copy_per_view = {"texture": (GEOMETRY.nv + 2) * (GEOMETRY.nu + 2) * 4,
                     "half": (GEOMETRY.nv + 1) * (GEOMETRY.nu + 1) * 8}.get(kernel, 0)
    warp_bytes = plan["slab_planes"] * GRID.ny * GRID.nx * 4 + plan["backprojection_chunk"] * copy_per_view
    assert traced_peak + warp_bytes <= budget, (traced_peak, warp_bytes)
    assert os.listdir(tmp_path) == ["proj.raw"]  # the spill file is anonymous


def test_fdk_streaming_outputs_and_sources_agree(tmp_path, reference):
    import h5py

    ref = reference["columns"]
    io.write_projections(tmp_path / "proj.h5", PROJECTIONS, GEOMETRY)
    with h5py.File(tmp_path / "proj.h5", "r") as f:
        from_dataset = fdk_streaming(f["projections"], GEOMETRY, GRID, memory_bytes="2MB", device="cpu")
    assert np.array_equal(bits(from_dataset), bits(ref))
    for name in ("vol.raw", "vol.h5", "vol.tif"):
        fdk_streaming(str(tmp_path / "proj.h5"), GEOMETRY, GRID, memory_bytes=600_000, out=str(tmp_path / name), device="cpu")
        vol, grid = io.read_volume(tmp_path / name)  # the raw file's grid comes from its sidecar
        assert grid == GRID and np.array_equal(bits(vol), bits(ref)), name
    side = json.loads((tmp_path / "vol.raw.json").read_text())
    assert side["cbct_raw"]["shape"] == list(GRID.shape) and side["provenance"]["device"] == "cpu"
    target = np.memmap(tmp_path / "mm.raw", dtype=np.float32, mode="w+", shape=GRID.shape)
    fdk_streaming(PROJECTIONS, GEOMETRY, GRID, memory_bytes="1MB", out=target, device="cpu")
    assert np.array_equal(bits(target), bits(ref))
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


def test_short_scan_streaming_matches_the_in_memory_fdk():
    rng = np.random.default_rng(4)
    g = circular_geometry(np.linspace(0, np.radians(250), 40), 90.0, 150.0, (0.9, 1.1), (20, 28))
    g = Geometry(g.source + rng.uniform(-1, 1, g.source.shape), g.detector, g.u, g.v, g.shape)
    p = rng.random((g.n_views, *g.shape), dtype=np.float32)
    ref = cbct.fdk(p, g, GRID, device="cpu", short_scan=True)
    got = np.empty(GRID.shape, np.float32)
    stats = {}
    fdk_streaming(p, g, GRID, memory_bytes=420_000, out=got, device="cpu", short_scan=True, stats=stats)
    assert len(stats["plan"]["slabs"]) >= 2
    assert np.array_equal(bits(got), bits(ref))


def test_emulated_device_path_streams_exactly_and_matches_the_host_filter(reference):
    """The CUDA data path (device filtering, device/host pools, staging copies) run on the CPU."""
    whole = fdk_streaming(PROJECTIONS, GEOMETRY, GRID, device="cpu", _separate_pools=True)
    for budget, out in ((500_000, "array"), (400_000, "writer")):
        stats = {}
        if out == "array":
            got = np.zeros(GRID.shape, np.float32)
            fdk_streaming(PROJECTIONS, GEOMETRY, GRID, memory_bytes=budget, out=got, device="cpu", stats=stats,
                          _separate_pools=True)
        else:
            pieces = {}
            fdk_streaming(PROJECTIONS, GEOMETRY, GRID, memory_bytes=budget, device="cpu", stats=stats,
                          out=lambda z, s: pieces.__setitem__(z, s.copy()), _separate_pools=True)
            got = np.concatenate([pieces[z] for z in sorted(pieces)])
        plan = stats["plan"]
        assert plan["device_filter"] and plan["separate_pools"] and len(plan["slabs"]) >= 2
        assert stats["peak_host_bytes"] <= budget and stats["peak_device_bytes"] <= budget
        assert np.array_equal(bits(got), bits(whole)), out
    ref = reference["columns"]
    assert np.abs(whole - ref).max() <= 1e-5 * np.abs(ref).max()  # device vs host FFT: rounding only


def test_budget_too_small_and_bad_arguments_are_one_line_errors():
    with pytest.raises(ValueError, match=r"^memory: .* is too small: .* needs at least .*; give a larger budget$"):
        fdk_streaming(PROJECTIONS, GEOMETRY, GRID, memory_bytes=100_000, out=lambda z, s: None, device="cpu")
    with pytest.raises(ValueError, match="returned volume needs at least"):
        fdk_streaming(PROJECTIONS, GEOMETRY, GRID, memory_bytes=300_000, device="cpu")
    with pytest.raises(ValueError, match="nan_policy: expected one of error, zero"):
        fdk_streaming(PROJECTIONS, GEOMETRY, GRID, nan_policy="ignore", device="cpu")
    with pytest.raises(ValueError, match=r"expected shape \(36, 20, 28\)"):
        fdk_streaming(PROJECTIONS[:5], GEOMETRY, GRID, device="cpu")
    with pytest.raises(ValueError, match="grid: some voxels lie behind"):
        fdk_streaming(PROJECTIONS, GEOMETRY, VolumeGrid(32, 8.0), device="cpu")


@pytest.mark.parametrize("text, expected", [
    ("8GB", 8 * 10**9), ("512MB", 512 * 10**6), ("2GiB", 2 * 2**30), ("1.5G", 1_500_000_000), ("800m", 800 * 10**6),
    ("4096", 4096), ("64 KiB", 65536), (" 3 tb ", 3 * 10**12), (12345, 12345),
])
def test_parse_memory(text, expected):
    assert parse_memory(text) == expected


@pytest.mark.parametrize("text", ["", "GB", "-1GB", "0", "1.5.2GB", "8 gigabytes", "nan", "1e9", True, 0, -5, "0.5"])
def test_parse_memory_rejects_nonsense(text):
    with pytest.raises(ValueError, match="^--memory: expected a"):
        parse_memory(text, "--memory")


def test_nan_policy_error_names_the_first_bad_view_and_zero_replaces(reference):
    bad = PROJECTIONS.copy()
    bad[17, 3, 4] = np.nan
    bad[30, 0, :] = np.inf
    with pytest.raises(NonFiniteProjectionsError, match=r"^projections: view 17 contains NaN or Inf values"):
        fdk_streaming(bad, GEOMETRY, GRID, memory_bytes=600_000, device="cpu")
    stats = {}
    got = fdk_streaming(bad, GEOMETRY, GRID, memory_bytes=600_000, device="cpu", nan_policy="zero", stats=stats)
    assert stats["non_finite_replaced"] == 1 + GEOMETRY.nu
    zeroed = np.where(np.isfinite(bad), bad, 0).astype(np.float32)
    assert np.array_equal(bits(got), bits(cbct.fdk(zeroed, GEOMETRY, GRID, device="cpu")))
    assert np.isnan(bad[17, 3, 4])  # the caller's array is not modified


def test_cpu_results_do_not_depend_on_the_thread_count(monkeypatch, reference):
    for threads in ("1", "3"):
        monkeypatch.setenv("CBCT_CPU_THREADS", threads)
        assert np.array_equal(bits(cbct.fdk(PROJECTIONS, GEOMETRY, GRID, device="cpu")), bits(reference["columns"]))
        got = fdk_streaming(PROJECTIONS, GEOMETRY, GRID, memory_bytes=600_000, device="cpu")
        assert np.array_equal(bits(got), bits(reference["columns"]))


def test_chunking_the_views_does_not_change_the_in_memory_fdk(monkeypatch, reference):
    import importlib

    fdk_module = importlib.import_module("cbct.fdk")
    monkeypatch.setattr(fdk_module, "_FDK_CHUNK_PIXELS", 3 * GEOMETRY.nv * GEOMETRY.nu)
    assert np.array_equal(bits(cbct.fdk(PROJECTIONS, GEOMETRY, GRID, device="cpu")), bits(reference["columns"]))


# -- forward projection ---------------------------------------------------------------------------
VOLUME = (RNG.random(GRID.shape, dtype=np.float32) - 0.25).astype(np.float32)


@pytest.mark.parametrize("method, kw", [("siddon", {}), ("raymarch", {"n_steps": 41})])
def test_forward_streaming_sweeps_slabs_bit_identically(tmp_path, method, kw):
    ref = cbct.forward_project(VOLUME, GEOMETRY, GRID, method=method, device="cpu", **kw)
    io.write_volume(tmp_path / "vol.h5", VOLUME, GRID)
    for budget, separate in ((400_000, False), (400_000, True)):
        stats = {}
        got = forward_project_streaming(str(tmp_path / "vol.h5"), GEOMETRY, GRID, memory_bytes=budget, method=method,
                                        device="cpu", stats=stats, _separate_pools=separate, **kw)
        plan = stats["plan"]
        assert not plan["resident"] and len(plan["slabs"]) >= 3 and stats["peak_host_bytes"] <= budget
        assert np.array_equal(bits(got), bits(ref)), (budget, separate)
    # to a file, view chunk by view chunk, with the volume in memory
    stats = {}
    forward_project_streaming(VOLUME, GEOMETRY, GRID, memory_bytes=320_000, out=str(tmp_path / "p.raw"), method=method,
                              device="cpu", stats=stats, **kw)
    assert stats["plan"]["view_chunk"] < GEOMETRY.n_views
    got, _ = io.read_projections(tmp_path / "p.raw", ref.shape)
    assert np.array_equal(bits(got), bits(ref))


def test_forward_streaming_joseph_builds_its_plane_copies_from_slabs_within_the_budget(tmp_path):
    """``method="joseph"``: the plane copies (x and y planes for this scan) are built from
    z-slabs of the file and kept; the result is the in-memory projector's, bit for bit, and the
    budget bounds the peak on both pools.  A budget below the copies is a one-line error whose
    figure is accepted."""
    import re

    from cbct.streaming import plan_forward

    ref = cbct.forward_project(VOLUME, GEOMETRY, GRID, method="joseph", n_steps=41, device="cpu")
    io.write_volume(tmp_path / "vol.h5", VOLUME, GRID)
    for budget, separate in ((800_000, False), (800_000, True)):
        stats = {}
        got = forward_project_streaming(str(tmp_path / "vol.h5"), GEOMETRY, GRID, memory_bytes=budget, method="joseph",
                                        n_steps=41, device="cpu", stats=stats, _separate_pools=separate)
        plan = stats["plan"]
        assert plan["resident"] and plan["method"] == "joseph" and tuple(plan["plane_axes"]) == (0, 1)
        assert plan["upload_planes"] < GRID.nz  # the copies were filled from several slabs
        assert max(stats["peak_host_bytes"], stats.get("peak_device_bytes", 0)) <= budget
        assert stats[("peak_device_bytes" if separate else "peak_host_bytes")] >= plan["copy_bytes"]
        assert np.array_equal(bits(got), bits(ref)), separate
    # the volume read in place, written to a file a chunk of views at a time
    stats = {}
    forward_project_streaming(VOLUME, GEOMETRY, GRID, memory_bytes=700_000, out=str(tmp_path / "p.raw"),
                              method="joseph", n_steps=41, device="cpu", stats=stats)
    assert stats["plan"]["view_chunk"] < GEOMETRY.n_views
    got, _ = io.read_projections(tmp_path / "p.raw", ref.shape)
    assert np.array_equal(bits(got), bits(ref))
    # float16 and quad copies: the in-memory samplers' numbers, the quads built one axis at a time
    for sampler, budget in (("half", 600_000), ("quads", 2_050_000), ("half-quads", 1_330_000)):
        ref = cbct.forward_project(VOLUME, GEOMETRY, GRID, method="joseph", n_steps=41, device="cpu", sampler=sampler)
        for separate in (False, True):
            stats = {}
            got = forward_project_streaming(str(tmp_path / "vol.h5"), GEOMETRY, GRID, memory_bytes=budget, method="joseph",
                                            n_steps=41, device="cpu", stats=stats, sampler=sampler, _separate_pools=separate)
            assert stats["plan"]["upload_planes"] < GRID.nz and stats["plan"]["sampler"] == sampler
            assert (stats["plan"]["build_bytes"] > 0) == ("quads" in sampler)
            assert max(stats["peak_host_bytes"], stats.get("peak_device_bytes", 0)) <= budget
            assert np.array_equal(bits(got), bits(ref)), (sampler, separate)
    with pytest.raises(ValueError, match="^sampler: expected one of 'exact', 'half', 'quads', 'half-quads' with method='joseph' when streaming"):
        forward_project_streaming(VOLUME, GEOMETRY, GRID, method="joseph", sampler="texture-quads", device="cpu")
    with pytest.raises(ValueError, match="^sampler: expected one of 'exact' with method='raymarch'"):
        forward_project_streaming(VOLUME, GEOMETRY, GRID, method="raymarch", sampler="half", device="cpu")
    units = {"B": 1, "KiB": 1024, "MiB": 2**20}
    for separate in (False, True):
        with pytest.raises(ValueError, match=r"^memory: .* too small: method='joseph' \(its plane copies .*method='raymarch'"):
            forward_project_streaming(VOLUME, GEOMETRY, GRID, memory_bytes=500_000, method="joseph", device="cpu",
                                      out=str(tmp_path / "q.raw"), _separate_pools=separate)
        with pytest.raises(ValueError) as refused:
            plan_forward(GEOMETRY, GRID, memory_bytes=500_000, device="cpu", result_in_memory=True,
                         separate_pools=separate, method="joseph")
        number, unit = re.findall(r"at least ([\d.]+) (B|KiB|MiB)", str(refused.value))[-1]
        accepted = plan_forward(GEOMETRY, GRID, memory_bytes=int(float(number) * units[unit]), device="cpu",
                                result_in_memory=True, separate_pools=separate, method="joseph")
        assert max(accepted.estimated_peak.values()) <= float(number) * units[unit]
    assert not (tmp_path / "q.raw").exists()


def test_forward_streaming_through_a_symmetric_scan_with_ray_ties():
    """A centred even grid and an untilted circle: central rays run exactly along voxel planes."""
    g = circular_geometry(np.radians([0, 45, 90, 180, 270]), 60.0, 100.0, 1.0, (16, 16))
    grid = VolumeGrid(16, 1.0)
    vol = np.random.default_rng(1).random(grid.shape, dtype=np.float32)
    ref = cbct.forward_project(vol, g, grid, device="cpu")
    for separate in (False, True):
        stats = {}
        # a Fortran-ordered copy: not readable in place, so the CPU path must stream it too
        got = forward_project_streaming(np.asfortranarray(vol), g, grid, memory_bytes=280_000, device="cpu",
                                        _separate_pools=separate, stats=stats)
        assert len(stats["plan"]["slabs"]) >= 3
        assert np.array_equal(bits(got), bits(ref))


# -- errors ---------------------------------------------------------------------------------------
def test_allocation_failures_become_one_line_memory_errors():
    with pytest.raises(DeviceMemoryError, match=r"^cuda:0: out of memory allocating 32\.0 GiB; give a smaller memory budget"):
        with memory_errors("cuda:0"):
            raise RuntimeError(f"Failed to allocate {32 * 2**30} bytes on device 'cuda:0'")
    with pytest.raises(DeviceMemoryError, match=r"^host: out of memory \(Unable to allocate"):
        with memory_errors("cpu"):
            raise MemoryError("Unable to allocate 9.00 TiB for an array with shape (10000000000000,)")
    with pytest.raises(RuntimeError, match="something else"):
        with memory_errors("cpu"):
            raise RuntimeError("something else")


# -- the command line -----------------------------------------------------------------------------
def _scan(folder, n_views=48, nu=40, nv=24, size=24, extra=""):
    cfg = write_circular_scan(folder, n_views=n_views, nv=nv, nu=nu, size=size, pitch_mm=1.2, extra=extra)
    rng = np.random.default_rng(3)
    rng.random((n_views, nv, nu), dtype=np.float32).astype("<f4").tofile(folder / "proj.raw")
    return cfg


def test_backproject_memory_option_gives_the_same_volume_and_records_provenance(tmp_path, capsys):
    cfg = _scan(tmp_path)
    assert main(["backproject", str(cfg), "-q"]) == 0
    whole = (tmp_path / "recon.raw").read_bytes()
    assert main(["backproject", str(cfg), "--memory", "400kB"]) == 0
    err = capsys.readouterr().err
    assert "memory budget 390.6 KiB" in err and "spilled to disk" in err
    assert (tmp_path / "recon.raw").read_bytes() == whole
    side = json.loads((tmp_path / "recon.raw.json").read_text())
    prov = side["provenance"]
    for key in ("cbct_version", "warp_version", "device", "device_name", "seed", "config_text", "command", "created_utc"):
        assert key in prov, key
    assert prov["cbct_version"] == cbct.__version__ and prov["device"] == "cpu" and prov["seed"].startswith("none")
    assert side["cbct_raw"]["voxel_size_mm"] == [1.0, 1.0, 1.0] and side["cbct_raw"]["shape"] == [24, 24, 24]
    # HDF5 and TIFF outputs carry the same record
    for ext in (".h5", ".tif"):
        cfg.write_text(cfg.read_text().replace(f"output file: recon{'.raw' if ext == '.h5' else '.h5'}", f"output file: recon{ext}"))
        assert main(["backproject", str(cfg), "-q", "--memory", "1MB"]) == 0
        vol, _ = io.read_volume(tmp_path / f"recon{ext}")
        assert vol.astype("<f4").tobytes() == whole
    prov_h5 = io.provenance_h5(tmp_path / "recon.h5")
    assert prov_h5["warp_version"] == prov["warp_version"] and prov_h5["device"] == "cpu"
    from PIL import Image

    with Image.open(tmp_path / "recon.tif") as im:
        meta = json.loads(im.tag_v2[270])["cbct"]
    assert meta["provenance"]["warp_version"] == prov["warp_version"] and meta["provenance"]["device"] == "cpu"


def test_backproject_nan_policy_on_the_command_line(tmp_path, capsys):
    cfg = _scan(tmp_path)
    p = np.fromfile(tmp_path / "proj.raw", dtype="<f4").reshape(48, 24, 40)
    p[29, 5, 6] = np.nan
    p.tofile(tmp_path / "proj.raw")
    (tmp_path / "recon.raw").write_bytes(b"previous result")
    assert main(["backproject", str(cfg)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[-1].startswith("cbct backproject: error: ") and "proj.raw: view 29 contains NaN or Inf values" in err[-1]
    assert "--nan-policy zero" in err[-1]
    assert (tmp_path / "recon.raw").read_bytes() == b"previous result"
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]
    assert main(["backproject", str(cfg), "--nan-policy", "zero"]) == 0
    assert "replaced 1 NaN/Inf projection values with 0" in capsys.readouterr().err
    p[29, 5, 6] = 0
    from cbct.config import load_config

    c = load_config(cfg)
    expected = cbct.fdk(p, c.geometry, c.grid, device="cpu")
    assert np.array_equal(bits(np.fromfile(tmp_path / "recon.raw", dtype="<f4").reshape(c.grid.shape)), bits(expected))


def test_project_memory_option_gives_the_same_projections(tmp_path, capsys):
    cfg = _scan(tmp_path)
    io.write_volume(tmp_path / "vol.h5", np.random.default_rng(2).random((24, 24, 24), dtype=np.float32),
                    VolumeGrid(24, 1.0))
    assert main(["project", str(cfg), str(tmp_path / "vol.h5"), "-o", str(tmp_path / "a.h5"), "-q"]) == 0
    assert main(["project", str(cfg), str(tmp_path / "vol.h5"), "-o", str(tmp_path / "b.h5"), "--memory", "330kB"]) == 0
    assert "the volume does not fit" in capsys.readouterr().err
    a, ga = io.read_projections(tmp_path / "a.h5")
    b, gb = io.read_projections(tmp_path / "b.h5")
    assert ga == gb and np.array_equal(bits(a), bits(b))
    assert io.provenance_h5(tmp_path / "b.h5")["device"] == "cpu"
    assert main(["project", str(cfg), "--phantom", "ball", "-o", str(tmp_path / "c.raw"), "--memory", "100kB", "-q"]) == 0
    assert main(["project", str(cfg), "--phantom", "ball", "-o", str(tmp_path / "d.raw"), "-q"]) == 0
    assert (tmp_path / "c.raw").read_bytes() == (tmp_path / "d.raw").read_bytes()
    assert main(["project", str(cfg), "--phantom", "ball", "-o", str(tmp_path / "e.raw"), "--memory", "lots"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--memory: expected a size such as 8GB" in err


def test_plan_is_reported_for_the_benchmark_sizes():
    """The 2048^3 plan on a 16 GB GPU budget: slabs aligned to the columns, views kept on the device."""
    g = circular_geometry(np.linspace(0, 2 * np.pi, 512, endpoint=False), 1000.0, 1500.0, 0.2, (1536, 2048))
    plan = plan_fdk(g, VolumeGrid(2048, 0.1), memory_bytes="16GB", device="cpu", separate_pools=True,
                    result_in_memory=False)
    assert plan.store == "device" and plan.device_filter
    assert all(z0 % 8 == 0 for z0, _ in plan.slabs) and plan.slabs[-1][1] == 2048
    assert max(plan.estimated_peak.values()) <= 16 * 10**9
    assert plan.slab_planes * 2048 * 2048 * 4 + plan.store_bytes <= 16 * 10**9


@pytest.mark.skipif(not cuda_available(), reason="no CUDA GPU")
def test_streaming_on_cuda_matches_the_in_memory_paths(tmp_path):
    """On a GPU: the device filter pairs rows across views, so FDK agrees to float rounding;
    the forward projector runs the same kernel on the same numbers, so bit for bit."""
    whole = cbct.fdk(PROJECTIONS, GEOMETRY, GRID, device="cuda")
    for budget in (400_000, 440_000):  # filtered views spilled to disk / kept on the device
        stats = {}
        got = np.zeros(GRID.shape, np.float32)
        fdk_streaming(PROJECTIONS, GEOMETRY, GRID, memory_bytes=budget, out=got, device="cuda", stats=stats)
        assert len(stats["plan"]["slabs"]) >= 2 and stats["peak_device_bytes"] <= budget
        assert np.abs(got - whole).max() <= 1e-5 * np.abs(whole).max()
    # no budget: the slabs come down through pinned staging (cbct.streaming._download); to a
    # file: through the planner's host staging, pinned on CUDA
    got = np.zeros(GRID.shape, np.float32)
    cbct.fdk(PROJECTIONS, GEOMETRY, GRID, device="cuda", out=got)
    assert np.abs(got - whole).max() <= 1e-5 * np.abs(whole).max()
    cbct.fdk(PROJECTIONS, GEOMETRY, GRID, device="cuda", out=str(tmp_path / "v.raw"), memory=440_000)
    assert np.abs(io.read_raw(tmp_path / "v.raw", GRID.shape) - whole).max() <= 1e-5 * np.abs(whole).max()
    ref = cbct.forward_project(VOLUME, GEOMETRY, GRID, device="cuda")
    got = np.zeros(ref.shape, np.float32)
    cbct.forward_project(VOLUME, GEOMETRY, GRID, device="cuda", out=got)
    assert np.array_equal(bits(got), bits(ref))
    cbct.forward_project(VOLUME, GEOMETRY, GRID, device="cuda", out=str(tmp_path / "p.raw"), memory=400_000)
    assert np.array_equal(bits(io.read_raw(tmp_path / "p.raw", ref.shape)), bits(ref))
    stats = {}
    got = forward_project_streaming(VOLUME, GEOMETRY, GRID, memory_bytes=400_000, device="cuda", stats=stats)
    assert not stats["plan"]["resident"]
    assert np.array_equal(bits(got), bits(ref))
    # Joseph: plane copies filled from uploaded slabs, the same kernel on the same copies
    ref = cbct.forward_project(VOLUME, GEOMETRY, GRID, method="joseph", n_steps=41, device="cuda")
    stats = {}
    got = forward_project_streaming(VOLUME, GEOMETRY, GRID, memory_bytes=800_000, method="joseph", n_steps=41,
                                    device="cuda", stats=stats)
    assert stats["plan"]["upload_planes"] < GRID.nz and stats["peak_device_bytes"] <= 800_000
    assert np.array_equal(bits(got), bits(ref))


def test_a_refused_budget_names_a_budget_that_is_accepted():
    """Whatever a budget is refused for, the figure the message gives last (the first unmet
    requirement, or the whole run's minimum when that is larger) is accepted, on both pools'
    planners, with the volume returned or written."""
    import re

    units = {"B": 1, "KiB": 1024, "MiB": 2**20, "GiB": 2**30}
    refused = 0
    for size, views, det in ((24, 30, (20, 28)), (40, 64, (32, 48))):
        grid = VolumeGrid(size, 1.0)
        g = circular_geometry(np.linspace(0, 2 * np.pi, views, endpoint=False), 200.0, 300.0, 1.0, det)
        for in_memory in (False, True):
            for pools in (False, True):
                for budget in np.geomspace(20e3, 8e6, 25).astype(int):
                    try:
                        plan_fdk(g, grid, memory_bytes=int(budget), device="cpu", result_in_memory=in_memory,
                                 separate_pools=pools)
                        continue
                    except ValueError as exc:
                        number, unit = re.findall(r"at least ([\d.]+) (B|KiB|MiB|GiB)", str(exc))[-1]
                    refused += 1
                    plan = plan_fdk(g, grid, memory_bytes=int(float(number) * units[unit]), device="cpu",
                                    result_in_memory=in_memory, separate_pools=pools)
                    assert max(plan.estimated_peak.values()) <= float(number) * units[unit]
    assert refused > 40


# -- one call per job: cbct.fdk / cbct.forward_project with memory= and out= -----------------------
def test_fdk_with_a_memory_budget_is_the_in_memory_fdk_and_reports_on_a_result(tmp_path, reference):
    from cbct.streaming import StreamResult

    raw = tmp_path / "proj.raw"
    PROJECTIONS.astype("<f4").tofile(raw)
    # the array back: same bits as without a budget, however the work was split
    assert np.array_equal(bits(cbct.fdk(str(raw), GEOMETRY, GRID, memory="800KB", device="cpu")), bits(reference["columns"]))
    got = np.full(GRID.shape, np.nan, np.float32)
    result = cbct.fdk(PROJECTIONS, GEOMETRY, GRID, memory=400_000, out=got, device="cpu", spill_dir=str(tmp_path))
    assert isinstance(result, StreamResult) and result.out is got
    assert np.array_equal(bits(got), bits(reference["columns"]))
    assert result.plan.store == "disk" and len(result.plan.slabs) >= 3 and 0 < result.peak_host_bytes <= 400_000
    assert result.non_finite_replaced == 0 and result.as_dict()["plan"]["slabs"] == [list(s) for s in result.plan.slabs]
    # a file, with provenance
    written = cbct.fdk(PROJECTIONS, GEOMETRY, GRID, out=str(tmp_path / "v.h5"), device="cpu", attrs={"note": "x"})
    volume, _ = io.read_volume(tmp_path / "v.h5")
    assert np.array_equal(bits(volume), bits(reference["columns"])) and written.plan.budget_bytes is None
    bad = PROJECTIONS.copy()
    bad[3, 2, 1] = np.nan
    zeroed = PROJECTIONS.copy()
    zeroed[3, 2, 1] = 0.0
    assert cbct.fdk(bad, GEOMETRY, GRID, nan_policy="zero", out=got, device="cpu").non_finite_replaced == 1
    assert np.array_equal(bits(got), bits(cbct.fdk(zeroed, GEOMETRY, GRID, device="cpu")))


def test_forward_project_with_a_memory_budget_is_the_in_memory_projection(tmp_path):
    ref = cbct.forward_project(VOLUME, GEOMETRY, GRID, device="cpu")
    io.write_volume(tmp_path / "vol.h5", VOLUME, GRID)
    assert np.array_equal(bits(cbct.forward_project(str(tmp_path / "vol.h5"), GEOMETRY, GRID, memory="800KB", device="cpu")),
                          bits(ref))
    got = np.empty(ref.shape, np.float32)
    result = cbct.forward_project(str(tmp_path / "vol.h5"), GEOMETRY, GRID, memory="400KB", out=got, device="cpu")
    assert np.array_equal(bits(got), bits(ref))
    assert not result.plan.resident and len(result.plan.slabs) >= 3 and result.peak_host_bytes <= 400_000


def test_streaming_options_that_do_not_apply_are_refused():
    with pytest.raises(ValueError, match="^attrs: provenance is written with a file output only"):
        cbct.fdk(PROJECTIONS, GEOMETRY, GRID, attrs={"a": 1}, device="cpu")
    with pytest.raises(ValueError, match="^spill_dir: only with a memory budget"):
        cbct.fdk(PROJECTIONS, GEOMETRY, GRID, spill_dir=".", device="cpu")
    with pytest.raises(ValueError, match="^return_device: not with memory="):
        cbct.fdk(PROJECTIONS, GEOMETRY, GRID, memory="8GB", return_device=True, device="cpu")
    with pytest.raises(ValueError, match="^return_device: not with memory="):
        cbct.forward_project(VOLUME, GEOMETRY, GRID, out=np.empty((36, 20, 28), np.float32), return_device=True, device="cpu")
    with pytest.raises(ValueError, match="^memory: expected a size such as 8GB"):
        cbct.forward_project(VOLUME, GEOMETRY, GRID, memory="lots", device="cpu")


def test_the_streaming_functions_are_deprecated_shims_of_the_one_call():
    with pytest.warns(DeprecationWarning, match=r"fdk_streaming is deprecated .* cbct.fdk\(\.\.\., memory=, out=\)"):
        got = fdk_streaming(PROJECTIONS, GEOMETRY, VolumeGrid(8, 1.0), memory_bytes="4MB", device="cpu")
    assert np.array_equal(bits(got), bits(cbct.fdk(PROJECTIONS, GEOMETRY, VolumeGrid(8, 1.0), device="cpu")))
    with pytest.warns(DeprecationWarning, match="forward_project_streaming is deprecated"):
        forward_project_streaming(VOLUME, GEOMETRY, GRID, out=lambda a, c: None, device="cpu")
