"""The ASTRA benchmark peer: its skip note and its layout conversion (ASTRA itself only where installed)."""

import numpy as np
import pytest

import cbct
from benchmarks import bench_astra


def test_projection_layout_round_trip_is_a_transpose():
    rng = np.random.default_rng(3)
    ours = rng.random((5, 3, 7), dtype=np.float32)  # (n_views, nv, nu)
    theirs = bench_astra.to_astra_projections(ours)
    assert theirs.shape == (3, 5, 7) and theirs.flags.c_contiguous
    assert theirs[2, 4, 6] == ours[4, 2, 6]
    np.testing.assert_array_equal(bench_astra.from_astra_projections(theirs), ours)


def test_without_a_cuda_astra_the_rows_are_skipped_with_a_note():
    rows = bench_astra.run(quick=True, device="cpu")
    assert len(rows) == 1 and rows[0]["skipped"] and rows[0]["note"]


def test_volume_window_is_the_grids_outer_faces():
    astra = pytest.importorskip("astra")
    grid = cbct.VolumeGrid((4, 5, 6), 2.0, origin_mm=(-3.0, 1.0, 10.0))  # (nz, ny, nx); centre of voxel 0
    geom = bench_astra.astra_vol_geom(astra, grid)
    assert (geom["GridRowCount"], geom["GridColCount"], geom["GridSliceCount"]) == (5, 6, 4)
    o = geom["option"]
    assert (o["WindowMinX"], o["WindowMaxX"]) == (-4.0, 8.0)
    assert (o["WindowMinY"], o["WindowMaxY"]) == (0.0, 10.0)
    assert (o["WindowMinZ"], o["WindowMaxZ"]) == (9.0, 17.0)


def test_results_md_gives_astras_time_over_ours_and_skips_list_details():
    from benchmarks.results_md import section

    rows = [{"area": "astra", "name": "fdk/ASTRA FDK_CUDA device->device (astra 2.5.0)", "seconds": 0.3},
            {"area": "astra", "name": "fdk/ours cbct.fdk (half) device->device", "seconds": 0.12},
            {"area": "astra", "name": "fdk accuracy/ours (half) vs phantom (central FOV)", "seconds": None,
             "rate": 0.125, "rate_unit": "rel. L2 error"},
            {"area": "calibration", "name": "refine_poses", "seconds": 1.0, "cost": [0.1, 0.2]}]
    text = section({"environment": {}, "rows": rows}, "run.json")
    assert "| FDK, device->device | 0.3 | cbct.fdk, half | 0.12 | 2.5x |" in text
    assert "| fdk accuracy/ours (half) vs phantom (central FOV) | 0.125 rel. L2 error |" in text
    assert "| calibration | refine_poses |" in text


def test_results_md_is_what_its_listed_runs_regenerate(capsys, tmp_path):
    """benchmarks/RESULTS.md is exactly what `python -m benchmarks.results_md` makes from the runs
    listed in RESULTS-runs.txt after the preamble (nobody edited a figure by hand, no listed run is
    missing), and rendering given runs without --out prints instead of overwriting the file."""
    import os

    from benchmarks import results_md

    with open(os.path.join(results_md.HERE, "RESULTS.md"), encoding="utf-8") as fh:
        committed = fh.read()
    runs = results_md._listed_runs()
    assert len(runs) >= 10 and all(os.path.isfile(r) for r in runs)
    assert results_md.render(runs, os.path.join(results_md.HERE, "RESULTS-preamble.md")) == committed
    before = os.path.getmtime(os.path.join(results_md.HERE, "RESULTS.md"))
    assert results_md.main([runs[0]]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("# Benchmark results") and os.path.basename(runs[0]) in printed
    assert os.path.getmtime(os.path.join(results_md.HERE, "RESULTS.md")) == before
    assert results_md.main([str(tmp_path / "missing.json")]) == 2
    assert "missing.json" in capsys.readouterr().err
