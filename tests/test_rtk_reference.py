"""cbct.fdk on the CPU against RTK's CPU FDK (a reference library, optional: ``itk-rtk``) and
the quick run of ``benchmarks/bench_rtk.py`` (so the side-by-side benchmark never rots).

Without itk-rtk the RTK comparison is skipped; the benchmark still runs and must report the
skip.  Timings are reported by the benchmark, never asserted.
"""

from __future__ import annotations


import pytest

from benchmarks import bench_rtk


from _helpers import installed as _installed  # noqa: E402


HAVE_RTK = _installed("itk-rtk")

# ITK's SWIG wrappers emit a DeprecationWarning for each wrapped type when imported
pytestmark = pytest.mark.filterwarnings("ignore:builtin type [sS]wig.* has no __module__ attribute:DeprecationWarning")


@pytest.fixture(scope="module")
def quick_rows():
    return {row["name"].split(" (itk-rtk")[0]: row for row in bench_rtk.run(quick=True)}


def test_quick_benchmark_reports_our_fdk_and_its_baseline(quick_rows):
    for name in ("fdk/ours (cbct.fdk, columns)", "fdk/ours voxel baseline", "stage/filtering",
                 "stage/backprojection/columns, CPU kernel", "stage/backprojection/columns, GPU-oriented kernel",
                 "stage/backprojection/voxel"):
        assert quick_rows[name]["seconds"] > 0 and quick_rows[name]["device"] == "cpu"
    # the column kernel and the plain voxel kernel compute the same sum (float rounding apart)
    assert quick_rows["accuracy/ours vs ours voxel baseline (in FOV)"]["rate"] < 1e-5
    # a 32^3 FDK of the Shepp-Logan phantom is blurred, but it is the phantom
    assert quick_rows["accuracy/ours vs phantom (in FOV)"]["rate"] < 0.5
    if not HAVE_RTK:
        assert quick_rows["fdk/rtk"]["skipped"] and "itk-rtk" in quick_rows["fdk/rtk"]["note"]


@pytest.mark.skipif(not HAVE_RTK, reason="itk-rtk not installed (optional reference: pip install itk-rtk)")
def test_our_cpu_fdk_matches_rtk_fdk(quick_rows):
    # same geometry, data, ramp and angular weights: the same function up to float rounding
    assert quick_rows["accuracy/ours vs rtk (in FOV)"]["rate"] < 1e-4
    assert quick_rows["fdk/rtk FDKConeBeamReconstructionFilter"]["seconds"] > 0
