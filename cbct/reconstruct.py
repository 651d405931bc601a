"""One call per job, whatever the memory: :func:`cbct.fdk` and :func:`cbct.forward_project`.

Without ``memory=`` or ``out=`` (and with the data as an array) they are the in-memory
functions :func:`cbct.fdk.fdk` and :func:`cbct.projectors.forward_project`.  With a memory
budget (bytes or text such as ``"8GB"``), an output target, or a file / HDF5 dataset as input,
they take the out-of-core path of :mod:`cbct.streaming`: views and z-slabs go through the device
within the budget, on the device and on the host each, and the result is bit-identical on the
CPU (float rounding on CUDA) to the in-memory one.

Return convention: the result in memory -- the array -- or, given ``out=``, a
:class:`cbct.streaming.StreamResult` (the plan, the peak memory per pool, NaN/Inf values
replaced) describing what was written there.

This module sits above :mod:`cbct.fdk`, :mod:`cbct.projectors` and :mod:`cbct.streaming` (which
drives their building blocks), so none of them imports another in a circle.
"""

from __future__ import annotations

import os
from importlib import import_module

from . import projectors as _projectors
from . import streaming as _streaming
from .frameworks import framework_arrays  # torch / CuPy / JAX arrays in, the same kind out

__all__ = ["fdk", "forward_project"]

# the submodule cbct.fdk (``from . import fdk`` would give the package's name ``cbct.fdk``, this
# module's own function)
_in_memory_fdk = import_module("cbct.fdk").fdk


def _check_options(out, memory, attrs, spill_dir=None, return_device: bool = False) -> None:
    """Refuse the streaming options that do not apply (one-line ``ValueError`` naming each)."""
    if attrs is not None and not isinstance(out, (str, os.PathLike)):
        raise ValueError("attrs: provenance is written with a file output only (out= a file name)")
    if spill_dir is not None and memory is None:
        raise ValueError("spill_dir: only with a memory budget (memory=), which is when filtered views may spill")
    if return_device and (memory is not None or out is not None):
        raise ValueError("return_device: not with memory= or out= (the result streams to out, or comes back as "
                         "a numpy array)")


# the keyword lists repeat the in-memory functions' and cbct.streaming's on purpose: this is the
# public signature users read (help(cbct.fdk)); both paths are tested to give the same bits
@framework_arrays(0)
def fdk(
    projections,
    geometry,
    grid,
    *,
    filter: str = "ram-lak",
    cutoff: float = 1.0,
    short_scan=None,
    angular_weights=True,
    device=None,
    progress=None,
    rotation_axis=None,
    return_device: bool = False,
    backprojector: str = "columns",
    memory=None,
    out=None,
    nan_policy: str = "error",
    spill_dir=None,
    attrs: dict | None = None,
):
    """FDK reconstruction for arbitrary per-view poses, in memory or streamed within a budget.

    Parameters
    ----------
    projections : array (n_views, nv, nu), file name, h5py dataset or :class:`cbct.io.BlockReader`
        Line integrals (mm x attenuation units).  An array (numpy, or a ``wp.array``) is used in
        memory; a file name (raw float32 LE, HDF5 dataset ``projections``, TIFF stack), a
        dataset or a reader is read a chunk of views at a time.
    geometry, grid, filter, cutoff, short_scan, angular_weights, device, rotation_axis, backprojector
        As for the in-memory :func:`cbct.fdk.fdk` (every voxel in front of the source in every view).
    progress : callable ``progress(done, total)``, optional
        In memory over views; streamed over filtering and backprojection work (``total`` is
        ``n_views * (1 + number of z-slabs)``; a ``takes_stage`` callable also gets ``stage=``).
    return_device : bool
        In memory only: return a ``wp.array`` on ``device`` (refused with ``memory`` or ``out``).
    memory : int (bytes), text such as ``"8GB"``, ``"512MB"``, ``"2GiB"``, or None (no limit)
        Bounds what this call allocates on the device and on the host (each): views are
        filtered in chunks and kept on the device, in host memory or in a spill file, and the
        volume is backprojected in z-slabs.  A budget too small for one slab or one view is a
        one-line ``ValueError`` giving the minimum.
    out : None, a file name, a writable array, a :class:`cbct.io.BlockWriter` or a callable
        None: return the volume.  A file name (``.raw``/``.vol``, ``.h5``, ``.tif``) is written
        slab by slab, atomically, with provenance ``attrs``; a float32 array, writable
        ``np.memmap`` or h5py dataset of the grid's shape, a writer, or ``out(z_start, slab)``
        receives the slabs.
    nan_policy : ``"error"`` or ``"zero"``
        NaN/Inf projections: a :class:`cbct.streaming.NonFiniteProjectionsError` (a
        ``ValueError``) naming the source and the first bad view, or set to 0 (the count is on
        the :class:`~cbct.streaming.StreamResult`; ``"zero"`` takes the streaming path).
    spill_dir : str, optional
        With ``memory``: folder of the anonymous spill file of filtered views (default the
        output's folder, else the system temporary folder).
    attrs : dict, optional
        Provenance for a file ``out`` (default: the device and the reconstruction options).

    Returns
    -------
    ndarray (nz, ny, nx) float32 in the projections' attenuation units (per mm for line
    integrals of 1/mm), a ``wp.array`` with ``return_device``, or, given ``out``, the
    :class:`cbct.streaming.StreamResult` of what was written there.
    """
    if memory is None and out is None and nan_policy == "error" and not _streaming.streamed_input(projections):
        _check_options(out, memory, attrs, spill_dir)
        return _in_memory_fdk(projections, geometry, grid, filter=filter, cutoff=cutoff, short_scan=short_scan,
                              angular_weights=angular_weights, device=device, progress=progress,
                              rotation_axis=rotation_axis, return_device=return_device, backprojector=backprojector)
    _check_options(out, memory, attrs, spill_dir, return_device)
    if return_device:
        raise ValueError("return_device: not with a file input or nan_policy='zero' (the result comes back as a "
                         "numpy array)")
    volume, result = _streaming._fdk_stream(
        projections, geometry, grid, memory_bytes=None if memory is None else _streaming.parse_memory(memory, "memory"),
        out=out, filter=filter, cutoff=cutoff, short_scan=short_scan, angular_weights=angular_weights,
        rotation_axis=rotation_axis, device=device, backprojector=backprojector, nan_policy=nan_policy,
        spill_dir=spill_dir, progress=progress, attrs=attrs)
    return volume if out is None else result


@framework_arrays(0)
def forward_project(
    volume,
    geometry,
    grid,
    *,
    method: str = "siddon",
    n_steps: int | None = None,
    step_mm: float | None = None,
    device=None,
    progress=None,
    return_device: bool = False,
    sampler: str = "exact",
    memory=None,
    out=None,
    attrs: dict | None = None,
):
    """Cone-beam line integrals of a voxel volume, in memory or streamed within a budget.

    Parameters
    ----------
    volume : array (nz, ny, nx), file name, h5py dataset or :class:`cbct.io.BlockReader`
        Attenuation per voxel on ``grid``.  An array (numpy, or a float32 ``wp.array``) is used
        in memory; a file name (raw float32 LE, HDF5 dataset ``volume``, TIFF stack), a dataset
        or a reader is read a z-slab at a time.
    geometry, grid, method, n_steps, step_mm, device, sampler
        As for the in-memory :func:`cbct.projectors.forward_project` (streamed, ``"joseph"``
        takes ``"exact"``, ``"half"``, ``"quads"`` and ``"half-quads"``; the texture samplers
        need the volume in memory).
    progress : callable ``progress(done, total)``, optional
        In memory over views; streamed over passes of views through the volume (``total`` is
        ``n_views``, or ``n_views * 2 * number of z-slabs`` when the volume is swept).
    return_device : bool
        In memory only: return a ``wp.array`` on ``device``.
    memory : int (bytes), text such as ``"8GB"``, or None (no limit)
        Bounds what this call allocates on the device and on the host (each): a volume that
        does not fit is swept in z-slabs for every chunk of views; ``"joseph"`` keeps its plane
        copies resident, so the budget must hold them.
    out : None, a file name, a writable array, a :class:`cbct.io.BlockWriter` or a callable
        None: return the projections.  A file name (``.raw``/``.vol``, ``.h5``, ``.tif``) is
        written chunk by chunk, atomically, with provenance ``attrs``; a float32 array,
        writable ``np.memmap`` or h5py dataset of shape ``(n_views, nv, nu)``, a writer, or
        ``out(view_start, chunk)`` receives the chunks.
    attrs : dict, optional
        Provenance for a file ``out``.

    Returns
    -------
    ndarray (n_views, nv, nu) float32 of line integrals (mm x attenuation units), a
    ``wp.array`` with ``return_device``, or, given ``out``, the
    :class:`cbct.streaming.StreamResult` of what was written there.
    """
    if memory is None and out is None and not _streaming.streamed_input(volume):
        _check_options(out, memory, attrs)
        return _projectors.forward_project(volume, geometry, grid, method=method, n_steps=n_steps, step_mm=step_mm,
                                           device=device, progress=progress, return_device=return_device,
                                           sampler=sampler)
    _check_options(out, memory, attrs, None, return_device)
    if return_device:
        raise ValueError("return_device: not with a file input (the result comes back as a numpy array)")
    projections, result = _streaming._forward_stream(
        volume, geometry, grid, memory_bytes=None if memory is None else _streaming.parse_memory(memory, "memory"),
        out=out, method=method, n_steps=n_steps, step_mm=step_mm, device=device, progress=progress, attrs=attrs,
        sampler=sampler)
    return projections if out is None else result
