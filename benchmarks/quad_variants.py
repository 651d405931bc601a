"""Settings of the quad-stack backprojection kernel that the benchmarks time beside the library's.

The library (``cbct.fdk._QUAD_KERNELS``) runs two settings of
:func:`kernels.quad_backprojection.backproject_quads_kernel`: ``quads-wide`` (CUDA ``columns``)
and ``quads-half2`` (``half``).  The runners-up below are kept so that a new GPU run can show
whether the choice still holds; :func:`register` makes them known to ``cbct.fdk._Backprojector``
for the length of a benchmark process (or a test).  Figures and the pruned variants:
``benchmarks/NOTES-gpu.md``.
"""

from __future__ import annotations

# name -> (voxels per column, float16 quads, rows clamped instead of tested, f16x2 row interpolation)
VARIANTS = {
    "quads-half-wide": (8, True, False, False),  # float16 quads, float32 arithmetic
    "quads-half-wide-clamp": (8, True, True, False),  # the same with clamped rows
    "quads16-half2": (16, True, True, True),  # "half"'s kernel with 16-voxel columns
}


def register(table=None) -> dict:
    """Add :data:`VARIANTS` to ``table`` (default ``cbct.fdk._QUAD_KERNELS``); returns the table."""
    if table is None:
        import importlib

        table = importlib.import_module("cbct.fdk")._QUAD_KERNELS  # the submodule (cbct.fdk is also the function)
    table.update(VARIANTS)
    return table
