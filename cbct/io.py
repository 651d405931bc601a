"""Reading and writing projections, volumes and geometry files.

Every writer is atomic: data go to a temporary file in the target folder that is renamed over the
target only once it is complete (:func:`atomic_write`, :func:`atomic_path`), so a failed or
interrupted run never leaves a truncated file where a good one is expected (a run killed with
SIGKILL may leave a hidden ``.NAME.cbct-tmp-PID-*`` file beside the target, never a partial
target, and the next run writing that target removes it).  A raw file and its sidecar are
committed as one unit.  Before writing, the free disk is checked against the output's size.
Large arrays are read and written block by block (:func:`open_projections_reader`,
:func:`open_volume_reader`, :func:`volume_writer`, :func:`projections_writer`), so memory stays
bounded however big the files are.  Every reader checks what it reads and raises a one-line
``ValueError`` naming the file (and line, key or dataset) and what was expected -- also for a
damaged file, whatever the library underneath (Pillow, h5py) raised.

Formats
-------
raw (``.raw``, ``.vol``)
    Headerless samples, float32 little-endian by default, C order: projections
    ``(n_views, nv, nu)``, volumes ``(nz, ny, nx)``.  The shape is not stored, so readers take it
    explicitly and check it against the file size (from ``os.stat``, before reading).  A volume
    opens in ImageJ with File > Import > Raw: 32-bit Real, width ``nx``, height ``ny``, number of
    images ``nz``, offset 0, little-endian (the dissertation appendix's instructions).
    The command line also writes a sidecar ``<file>.json`` (:func:`write_sidecar`): the shape,
    the grid or geometry, and the provenance (package and Warp versions, device, command,
    configuration, seed); readers use it when no shape or grid is given.

HDF5 (``.h5``, ``.hdf5``)
    Projections::

        /projections           (n_views, nv, nu) float32, attrs units="line integral (mm^-1 * mm)",
                               axes="view, row (v), column (u)"
        /geometry              group, attrs detector_shape=(nv, nu), convention (text), units="mm"
        /geometry/source       (n_views, 3) float64, mm   source positions
        /geometry/detector     (n_views, 3) float64, mm   detector centres
        /geometry/u            (n_views, 3) float64, mm   column axis, one pixel pitch long
        /geometry/v            (n_views, 3) float64, mm   row axis, one pixel pitch long

    Volumes::

        /volume                (nz, ny, nx) float32, attrs voxel_size_mm=(dx, dy, dz),
                               origin_mm=(x, y, z) (centre of voxel [0, 0, 0]), units, axes="z, y, x"

    Both carry provenance as root attributes: ``cbct_version``, ``warp_version``,
    ``created_utc`` and whatever the caller passes (the CLI adds ``command``, ``arguments``,
    ``config_text``, ``device``, ``device_name``, ``seed``; see :mod:`cbct.provenance`).  Datasets are chunked one view /
    one slice per chunk and optionally gzip-compressed (with the shuffle filter).

TIFF (``.tif``, ``.tiff``)
    Multi-page float32 (SampleFormat IEEE float, one sample per pixel, uncompressed or deflate):
    one page per volume slice (z) or per projection view.  The first page's ImageDescription
    holds JSON metadata (``{"cbct": {...}}``) with the grid (``voxel_size_mm``, ``origin_mm``) or
    the geometry (ASTRA ``cone_vec`` rows and ``detector_shape``), so round trips are exact,
    and the provenance (``"provenance": {...}``) when the writer is given one.
    Pages are written with Pillow, which ImageIO installs and uses for TIFF; ImageJ, Fiji and
    tifffile read the stacks.  Pillow writes classic TIFF, so one stack is limited to 4 GiB.

PNG (``.png``)
    8- or 16-bit greyscale display images of one slice, windowed (:func:`window_image`).

Text files
    * angles file: one view angle per line in DEGREES (the appendix's ``raw_AngleN.txt``);
    * pose file / ASTRA ``cone_vec`` file: one view per line, 12 numbers
      ``sx sy sz dx dy dz ux uy uz vx vy vz`` in mm -- source, detector centre and the
      pixel-pitch-scaled column (``u``) and row (``v``) axes (:mod:`cbct.geometry`, the ASTRA
      ``cone_vec`` convention).  Whitespace or commas separate the numbers.

    Blank lines and ``#`` comments are ignored in both.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os

import numpy as np

# atomic writes live in the foundation (cbct.atomic); re-exported here, where callers found them first
from .atomic import (_check_target, atomic_path, atomic_paths, atomic_write, remove_leftover_temporaries,  # noqa: F401
                     temporary_path)
from .geometry import Geometry, VolumeGrid, _check_geometry, _check_grid
from .volume_formats import ITK_EXTENSIONS, itk_extension, itk_volume_shape, read_itk_volume, write_itk_volume

__all__ = [
    "atomic_write",
    "atomic_path",
    "remove_leftover_temporaries",
    "file_format",
    "read_raw",
    "check_raw_size",
    "write_raw",
    "read_angles",
    "write_angles",
    "read_poses",
    "write_poses",
    "read_cone_vec",
    "write_cone_vec",
    "write_projections_h5",
    "read_projections_h5",
    "write_volume_h5",
    "read_volume_h5",
    "provenance_h5",
    "write_tiff_stack",
    "read_tiff_stack",
    "window_image",
    "write_png",
    "write_volume",
    "read_volume",
    "write_projections",
    "read_projections",
    "projections_file_shape",
    "projections_file_geometry",
    "volume_file_shape",
    "check_output_space",
    "BlockReader",
    "BlockWriter",
    "open_projections_reader",
    "open_volume_reader",
    "volume_writer",
    "projections_writer",
    "array_writer",
    "sidecar_path",
    "write_sidecar",
    "read_sidecar",
]

# extension -> format name
FORMATS = {
    ".raw": "raw",
    ".vol": "raw",
    ".h5": "hdf5",
    ".hdf5": "hdf5",
    ".tif": "tiff",
    ".tiff": "tiff",
}

PROJECTION_UNITS = "line integral (mm^-1 * mm)"
VOLUME_UNITS = "attenuation (mm^-1)"
GEOMETRY_CONVENTION = (
    "pixel (row j, column i) is centred at detector + (i - (nu-1)/2) u + (j - (nv-1)/2) v; "
    "u, v are one pixel pitch long (ASTRA cone_vec); world frame right-handed, isocentre at origin"
)
_RAW_DTYPE = "<f4"
_WRITE_BLOCK_BYTES = 64 << 20  # raw writes go out in slabs of about this size (bounded extra memory)


# -- damaged files ------------------------------------------------------------------------------
def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


_FORMAT_NAMES = {"raw": "raw file", "hdf5": "HDF5 file", "tiff": "TIFF"}


@contextlib.contextmanager
def _file_errors(path: str, library_value_errors: bool = False):
    """Whatever a reading library raises on a damaged file -- Pillow's ``TypeError: Missing
    dimensions``, ``SyntaxError``, ``KeyError``, ``EOFError``, ``struct.error``, ``zlib.error``,
    h5py's ``OSError``/``RuntimeError``/``KeyError`` -- becomes one ``ValueError`` naming the
    file (an operating-system error keeps its reason: permission denied, I/O error).  Pillow's
    warnings about damaged tags are dropped (the error says what matters).  ``MemoryError``
    passes through (the command line reports it with its own advice)."""
    import warnings

    kind = _FORMAT_NAMES.get(FORMATS.get(os.path.splitext(path)[1].lower(), ""), "file")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            yield
        except ValueError as exc:
            # ours (naming the file, or an argument) pass; inside a library call (library_value_errors)
            # a ValueError such as Pillow's "broken data stream" means a damaged file
            if not library_value_errors or str(exc).startswith(path):
                raise
            raise ValueError(f"{path}: damaged or unsupported {kind} ({_first_line(exc)})") from None
        except MemoryError:
            raise
        except OSError as exc:
            if exc.errno is not None and exc.strerror:
                raise ValueError(f"{path}: {exc.strerror}") from None
            raise ValueError(f"{path}: damaged or unsupported {kind} ({_first_line(exc)})") from None
        except Exception as exc:  # noqa: BLE001 - any other failure inside the library means a damaged file
            raise ValueError(f"{path}: damaged or unsupported {kind} ({_first_line(exc)})") from None


def _tiff_errors(path: str):
    """:func:`_file_errors` around Pillow calls (whose ValueErrors mean a damaged file)."""
    return _file_errors(path, library_value_errors=True)


def _names_damaged_file(func):
    """Decorator for a reader whose first argument is a file name (or an array, passed through):
    every failure reading the file is a ``ValueError`` naming it (:func:`_file_errors`)."""
    import functools

    @functools.wraps(func)
    def wrapper(source, *args, **kwargs):
        if not isinstance(source, (str, bytes, os.PathLike)):
            return func(source, *args, **kwargs)
        path = os.fsdecode(source)
        library = FORMATS.get(os.path.splitext(path)[1].lower()) in ("hdf5", "tiff")
        with _file_errors(path, library_value_errors=library):
            return func(source, *args, **kwargs)

    return wrapper


def file_format(path, what: str | None = None) -> str:
    """``"raw"``, ``"hdf5"`` or ``"tiff"`` from the extension of ``path`` (case-insensitive).

    ``what`` (e.g. ``"scan.cfg line 3: 'output file'"``) prefixes the error message.
    ``"itk"`` for the volume formats of :mod:`cbct.volume_formats` (``.mha``, ``.mhd``,
    ``.nrrd``, ``.nii``, ``.nii.gz``).
    """
    if itk_extension(path):
        return "itk"
    ext = os.path.splitext(os.fspath(path))[1].lower()
    try:
        return FORMATS[ext]
    except KeyError:
        expected = ", ".join([*FORMATS, *ITK_EXTENSIONS])
        prefix = f"{what}: " if what else ""
        raise ValueError(f"{prefix}{os.fspath(path)}: unknown extension {ext!r} (expected one of {expected})") from None


def _provenance(extra: dict | None) -> dict:
    """Root attributes of an output: ``cbct_version``, ``warp_version``, ``created_utc`` and
    ``extra`` (the command line adds command, arguments, device, seed and configuration)."""
    from .provenance import software_versions

    versions = software_versions()
    attrs = {"cbct_version": versions["cbct_version"], "warp_version": versions["warp_version"],
             "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat()}
    for key, value in (extra or {}).items():
        attrs[str(key)] = value if isinstance(value, (int, float, np.number, np.ndarray)) else str(value)
    return attrs


def _json_provenance(attrs: dict | None) -> dict:
    """:func:`_provenance` as JSON-able values (for TIFF descriptions and raw sidecars)."""
    out = {}
    for key, value in _provenance(attrs).items():
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, np.generic):
            value = value.item()
        out[key] = value
    return out


SIDECAR_SUFFIX = ".json"


def sidecar_path(path) -> str:
    """The metadata file written next to a raw output: ``<output>.json``."""
    return os.fspath(path) + SIDECAR_SUFFIX


def write_sidecar(path, info: dict, attrs: dict | None = None) -> None:
    """Write ``<path>.json`` describing the raw file ``path`` (atomically).

    Layout: ``{"cbct_raw": {"dtype": "float32 little-endian", "order": "C", "shape": [...],
    "axes": ..., "kind": "volume" | "projections", and the grid (``voxel_size_mm``,
    ``origin_mm``) or geometry (``detector_shape``, ASTRA ``cone_vec`` rows)},
    "provenance": {cbct_version, warp_version, created_utc, command, device, seed, ...}}``.
    """
    with atomic_write(sidecar_path(path), "w") as f:
        _dump_sidecar(f, info, attrs)


def _dump_sidecar(f, info: dict, attrs: dict | None) -> None:
    payload = {"cbct_raw": {"dtype": "float32 little-endian", "order": "C", **info}, "provenance": _json_provenance(attrs)}
    json.dump(payload, f, indent=1, default=str)
    f.write("\n")
    f.flush()
    os.fsync(f.fileno())


def read_sidecar(path) -> dict | None:
    """The ``cbct_raw`` entry of ``<path>.json`` (see :func:`write_sidecar`), or None when there
    is no readable sidecar."""
    side = sidecar_path(path)
    if not os.path.isfile(side):
        return None
    try:
        with open(side, encoding="utf-8") as f:
            data = json.load(f)
        info = data["cbct_raw"]
        return info if isinstance(info, dict) else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _require_file(path) -> str:
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"{path}: file does not exist")
    if not os.path.isfile(path):
        raise ValueError(f"{path}: is not a regular file")
    return path


# -- raw ----------------------------------------------------------------------------------------
def _shape_tuple(shape, what="shape") -> tuple[int, ...]:
    try:
        shape = tuple(int(n) for n in np.atleast_1d(shape))
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected a tuple of positive integers, got {shape!r}") from None
    if not shape or any(n <= 0 for n in shape):
        raise ValueError(f"{what}: expected a tuple of positive integers, got {shape!r}")
    return shape


def _raw_dtype(dtype) -> np.dtype:
    """``dtype`` as a numpy integer or float dtype; anything else is a ``ValueError`` naming it."""
    try:
        d = None if dtype is None else np.dtype(dtype)  # np.dtype(None) would be float64
    except (TypeError, ValueError):
        d = None
    if d is None or d.kind not in "iuf":
        raise ValueError(f"dtype: expected a numpy integer or float dtype such as '<f4', '<u2' or '>i2', got {dtype!r}")
    return d


@_names_damaged_file
def check_raw_size(path: str, shape, itemsize: int, offset: int = 0) -> int:
    """The byte count a raw file of ``shape`` samples of ``itemsize`` bytes after ``offset`` bytes
    must have; a ``ValueError`` giving both sizes when ``path`` has another (checked before any
    read, so a wrong shape or a truncated file is never read as data)."""
    expected = int(offset) + int(np.prod(shape, dtype=np.int64)) * int(itemsize)
    actual = os.stat(path).st_size
    if actual != expected:
        dims = " x ".join(str(int(n)) for n in shape)
        raise ValueError(f"{path}: file has {actual} bytes, expected {expected} ({dims} samples of {int(itemsize)} "
                         f"bytes" + (f" + {int(offset)} offset" if offset else "") + ")")
    return expected


def read_raw(path, shape, dtype=_RAW_DTYPE, *, offset: int = 0, mmap: bool = False) -> np.ndarray:
    """Read a headerless raw file of ``shape`` samples of ``dtype`` (C order).

    Parameters
    ----------
    path : file name.
    shape : array shape, e.g. ``(n_views, nv, nu)`` or ``(nz, ny, nx)``.
    dtype : numpy integer or float dtype, with explicit byte order; default float32
        little-endian (``"<f4"``).  Anything else is a ``ValueError`` naming ``dtype``.
    offset : bytes to skip at the start of the file.
    mmap : return a read-only ``np.memmap`` instead of reading into memory.

    The file size is checked (``os.stat``) against ``offset + prod(shape) * itemsize`` before
    anything is read; a mismatch is a ``ValueError`` giving both sizes.  The result has the
    native byte order when read into memory.
    """
    path = _require_file(path)
    shape = _shape_tuple(shape)
    dtype = _raw_dtype(dtype)
    offset = int(offset)
    if offset < 0:
        raise ValueError(f"offset: expected a non-negative byte count, got {offset}")
    check_raw_size(path, shape, dtype.itemsize, offset)
    if mmap:
        return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape)
    with open(path, "rb") as f:
        f.seek(offset)
        data = np.fromfile(f, dtype=dtype, count=int(np.prod(shape, dtype=np.int64)))
    data = data.reshape(shape)
    return data.astype(dtype.newbyteorder("="), copy=False)


def write_raw(path, array, dtype=_RAW_DTYPE) -> None:
    """Write ``array`` as headerless raw samples of ``dtype`` (default float32 little-endian), C order.

    ``dtype``: a numpy integer or float dtype; ``array``: real numbers (complex or object data
    is a ``ValueError`` naming the array, as for the other writers).  Written atomically, slab
    by slab along the first axis, so memory stays bounded.
    """
    dtype = _raw_dtype(dtype)
    array = np.asarray(array)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"array: expected real numbers (stored as {dtype}), got dtype {array.dtype}")
    if array.ndim == 0:
        raise ValueError("array: expected at least one dimension")
    rows_per_block = max(1, _WRITE_BLOCK_BYTES // max(1, int(np.prod(array.shape[1:], dtype=np.int64)) * dtype.itemsize))
    with atomic_write(path, "wb") as f:
        for start in range(0, array.shape[0], rows_per_block):
            block = np.ascontiguousarray(array[start : start + rows_per_block], dtype=dtype)
            f.write(memoryview(block).cast("B"))
        _drop_stale_sidecar(path)  # before the rename: an old sidecar never describes the new data


# -- text files ---------------------------------------------------------------------------------
def _clip(text: str, limit: int = 60) -> str:
    """``repr`` of a line for an error message, shortened."""
    return repr(text if len(text) <= limit else text[: limit - 3] + "...")


def _numeric_lines(path, what: str) -> list[tuple[int, str]]:
    """(line number, content) of the non-blank, non-comment lines of a text file."""
    path = _require_file(path)
    try:
        with open(path, encoding="utf-8-sig") as f:  # a byte-order mark is not part of the first line
            text = f.read()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file (expected {what})") from None
    lines = []
    for number, line in enumerate(text.splitlines(), start=1):
        content = line.split("#", 1)[0].strip()
        if content:
            lines.append((number, content))
    return lines


@_names_damaged_file
def read_angles(path, expected_count: int | None = None) -> np.ndarray:
    """Read an angles file: one view angle per line, in DEGREES.  Returns float64 degrees.

    ``expected_count`` (the config's number of projections) must equal the number of angles
    when given.  Non-numeric or non-finite lines and lines with more than one number are
    errors naming the line.
    """
    lines = _numeric_lines(path, "an angles file (one angle in degrees per line)")
    values = np.empty(len(lines), dtype=np.float64)
    for k, (number, content) in enumerate(lines):
        # a per-line parse: the files are one short line per view (hundreds), not per pixel
        fields = content.replace(",", " ").split()
        if len(fields) != 1:
            raise ValueError(f"{path} line {number}: expected one angle in degrees, got {_clip(content)}")
        try:
            values[k] = float(fields[0])
        except ValueError:
            raise ValueError(f"{path} line {number}: expected an angle in degrees, got {_clip(content)}") from None
        if not np.isfinite(values[k]):
            raise ValueError(f"{path} line {number}: expected a finite angle in degrees, got {_clip(content)}")
    if not lines:
        raise ValueError(f"{path}: no angles found (expected one angle in degrees per line)")
    if expected_count is not None and len(values) != int(expected_count):
        raise ValueError(f"{path}: found {len(values)} angles, expected {int(expected_count)} (one per projection)")
    return values


def write_angles(path, angles_deg) -> None:
    """Write an angles file (one angle in degrees per line; shortest exact float text).

    ``angles_deg``: a 1-D array ``(n_views,)`` of finite angles in degrees; anything else
    (a 2-D array, a scalar, text, complex numbers) is a ``ValueError`` naming ``angles_deg``.
    Written atomically.
    """
    angles = np.asarray(angles_deg)
    if angles.dtype.kind not in "iuf":
        raise ValueError(f"angles_deg: expected real numbers (angles in degrees), got dtype {angles.dtype}")
    if angles.ndim != 1:
        raise ValueError(f"angles_deg: expected a 1-D array (n_views,) of angles in degrees, got shape {angles.shape}")
    angles = angles.astype(np.float64)
    if angles.size == 0 or not np.all(np.isfinite(angles)):
        raise ValueError("angles_deg: expected a non-empty array of finite angles")
    with atomic_write(path, "w") as f:
        f.write("".join(f"{a!r}\n" for a in angles.tolist()))


def _read_rows12(path, what: str, expected_count: int | None) -> tuple[np.ndarray, list[int]]:
    lines = _numeric_lines(path, what)
    if not lines:
        raise ValueError(f"{path}: no views found (expected {what})")
    rows = np.empty((len(lines), 12), dtype=np.float64)
    for k, (number, content) in enumerate(lines):
        fields = content.replace(",", " ").split()
        if len(fields) != 12:
            raise ValueError(
                f"{path} line {number}: expected 12 numbers (sx sy sz dx dy dz ux uy uz vx vy vz), got {len(fields)}"
            )
        try:
            rows[k] = [float(x) for x in fields]
        except ValueError:
            raise ValueError(f"{path} line {number}: expected 12 numbers, got {_clip(content)}") from None
        if not np.all(np.isfinite(rows[k])):
            raise ValueError(f"{path} line {number}: expected finite numbers, got {_clip(content)}")
    if expected_count is not None and len(rows) != int(expected_count):
        raise ValueError(f"{path}: found {len(rows)} views, expected {int(expected_count)} (one per projection)")
    return rows, [number for number, _ in lines]


def _geometry_from_rows(path, rows, line_numbers, shape) -> Geometry:
    source, detector, u, v = rows[:, 0:3], rows[:, 3:6], rows[:, 6:9], rows[:, 9:12]
    normal = np.cross(u, v)
    nlen = np.linalg.norm(normal, axis=1)
    scale = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
    bad = np.flatnonzero(~(nlen > 1e-9 * np.maximum(scale, 1e-300)))
    if bad.size:
        raise ValueError(
            f"{path} line {line_numbers[bad[0]]}: degenerate pose, detector axes u and v are parallel or zero"
        )
    depth = np.einsum("ij,ij->i", detector - source, normal / nlen[:, None])
    bad = np.flatnonzero(np.abs(depth) <= 1e-9 * (np.linalg.norm(detector - source, axis=1) + np.sqrt(scale)))
    if bad.size:
        raise ValueError(f"{path} line {line_numbers[bad[0]]}: degenerate pose, source lies on the detector plane")
    try:
        return Geometry(source, detector, u, v, shape)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


@_names_damaged_file
def read_poses(path, shape, expected_count: int | None = None) -> Geometry:
    """Read a pose file (one view per line, ``sx sy sz dx dy dz ux uy uz vx vy vz`` in mm).

    ``shape`` is the detector ``(nv, nu)``.  Wrong column counts, non-numeric values and
    degenerate poses (``u`` parallel to ``v`` or zero, source on the detector plane) are errors
    naming the line; ``expected_count`` must match the number of views when given.
    """
    rows, numbers = _read_rows12(path, "a pose file (12 numbers per line)", expected_count)
    return _geometry_from_rows(os.fspath(path), rows, numbers, shape)


def _write_rows12(path, geometry: Geometry, header: str) -> None:
    rows = geometry.to_cone_vec()
    with atomic_write(path, "w") as f:
        f.write(header)
        f.write("".join(" ".join(repr(x) for x in row) + "\n" for row in rows.tolist()))


def write_poses(path, geometry: Geometry) -> None:
    """Write a pose file for ``geometry`` (exact float text; the detector shape is not stored)."""
    _write_rows12(
        path,
        geometry,
        f"# cbct pose file: {geometry.n_views} views, detector {geometry.nv} x {geometry.nu} (rows x columns)\n"
        "# sx sy sz dx dy dz ux uy uz vx vy vz (mm): source, detector centre, column and row pixel axes\n",
    )


@_names_damaged_file
def read_cone_vec(path, shape, expected_count: int | None = None) -> Geometry:
    """Read an ASTRA ``cone_vec`` text file (rows of 12 numbers, whitespace- or comma-separated).

    ASTRA's vectors follow the same convention as this package's views (source, detector
    centre, ``u`` from pixel (0,0) to (0,1), ``v`` from (0,0) to (1,0)), so the rows are used as
    they are; ``shape`` is ``(det_row_count, det_col_count)``.  Note ASTRA orders projection
    data ``(det_row, view, det_col)``: transpose with ``np.swapaxes(data, 0, 1)``.
    """
    rows, numbers = _read_rows12(path, "a cone_vec file (12 numbers per line)", expected_count)
    return _geometry_from_rows(os.fspath(path), rows, numbers, shape)


def write_cone_vec(path, geometry: Geometry) -> None:
    """Write ``geometry.to_cone_vec()`` as an ASTRA-style text file (``np.loadtxt`` reads it)."""
    _write_rows12(
        path,
        geometry,
        f"# ASTRA cone_vec: {geometry.n_views} views, det_row_count {geometry.nv}, det_col_count {geometry.nu}\n",
    )


# -- HDF5 ---------------------------------------------------------------------------------------
def _h5py():
    import h5py

    return h5py


def _compression_kwargs(compression, level) -> dict:
    if compression in (None, False, "none"):
        return {}
    if compression in (True, "gzip"):
        level = 4 if level is None else int(level)
        if not 0 <= level <= 9:
            raise ValueError(f"compression_level: expected 0..9, got {level}")
        return {"compression": "gzip", "compression_opts": level, "shuffle": True}
    raise ValueError(f"compression: expected None or 'gzip', got {compression!r}")


def _h5_projections_dataset(f, geometry: Geometry, kw: dict):
    n, (nv, nu) = geometry.n_views, geometry.shape
    d = f.create_dataset("projections", shape=(n, nv, nu), dtype="<f4", chunks=(1, nv, nu), **kw)
    d.attrs["units"] = PROJECTION_UNITS
    d.attrs["axes"] = "view, row (v), column (u)"
    g = f.create_group("geometry")
    g.attrs["detector_shape"] = np.array(geometry.shape, dtype=np.int64)
    g.attrs["units"] = "mm"
    g.attrs["convention"] = GEOMETRY_CONVENTION
    for name in ("source", "detector", "u", "v"):
        ds = g.create_dataset(name, data=getattr(geometry, name).astype("<f8"))
        ds.attrs["units"] = "mm"
    return d


def _h5_volume_dataset(f, grid: VolumeGrid, kw: dict):
    nz, ny, nx = grid.shape
    d = f.create_dataset("volume", shape=grid.shape, dtype="<f4", chunks=(1, ny, nx), **kw)
    d.attrs["voxel_size_mm"] = np.array(grid.voxel_size_mm, dtype=np.float64)
    d.attrs["origin_mm"] = np.array(grid.origin_mm, dtype=np.float64)
    d.attrs["units"] = VOLUME_UNITS
    d.attrs["axes"] = "z, y, x"
    d.attrs["origin_is"] = "world position (x, y, z) of the centre of voxel [0, 0, 0], mm"
    return d


def write_projections_h5(path, projections, geometry: Geometry, *, compression=None, compression_level=None, attrs=None) -> None:
    """Write projections ``(n_views, nv, nu)`` and their geometry to HDF5 (layout in the module doc).

    ``compression``: None or ``"gzip"`` (level ``compression_level``, default 4); ``attrs``:
    extra provenance attributes for the file root.
    """
    projections = np.asarray(projections)
    _check_projections(projections, geometry)
    with _h5_writer(path, (geometry.n_views, *geometry.shape), lambda f, kw: _h5_projections_dataset(f, geometry, kw),
                    compression, compression_level, attrs) as out:
        for start in range(0, len(projections), 16):
            out.write(start, projections[start : start + 16])


def _open_h5(path):
    h5py = _h5py()
    path = _require_file(path)
    try:
        return h5py.File(path, "r")
    except OSError:
        raise ValueError(f"{path}: not an HDF5 file") from None


def _dataset(f, path, name, ndim, what):
    import h5py

    if name not in f or not isinstance(f[name], h5py.Dataset):
        raise ValueError(f"{path}: no dataset {name!r} (expected {what})")
    d = f[name]
    if d.ndim != ndim:
        raise ValueError(f"{path}: dataset {name!r} has shape {d.shape}, expected {ndim} dimensions ({what})")
    if d.dtype.kind not in "fiu":
        raise ValueError(f"{path}: dataset {name!r} has type {d.dtype}, expected numbers")
    return d


def _read_geometry_h5(f, path) -> Geometry:
    if "geometry" not in f:
        raise ValueError(f"{path}: no 'geometry' group (expected geometry/source, detector, u, v)")
    g = f["geometry"]
    if "detector_shape" not in g.attrs:
        raise ValueError(f"{path}: geometry has no 'detector_shape' attribute (expected (nv, nu))")
    arrays = {}
    for name in ("source", "detector", "u", "v"):
        arrays[name] = _dataset(g, f"{path}: geometry", name, 2, "(n_views, 3) in mm")[()].astype(np.float64)
    try:
        return Geometry(arrays["source"], arrays["detector"], arrays["u"], arrays["v"], tuple(int(x) for x in g.attrs["detector_shape"]))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


@_names_damaged_file
def read_projections_h5(path, *, geometry: bool = True):
    """Read ``(projections float32 (n_views, nv, nu), Geometry)`` from an HDF5 file.

    With ``geometry=False`` the geometry group is not required and ``None`` is returned for it.
    """
    path = os.fspath(path)
    with _open_h5(path) as f:
        d = _dataset(f, path, "projections", 3, "(n_views, nv, nu)")
        data = d[()].astype(np.float32, copy=False)
        geom = _read_geometry_h5(f, path) if geometry else None
    if geom is not None:
        try:
            _check_projections(data, geom)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
    return data, geom


def write_volume_h5(path, volume, grid: VolumeGrid, *, compression=None, compression_level=None, attrs=None) -> None:
    """Write a volume ``(nz, ny, nx)`` with its grid to HDF5 (layout in the module doc)."""
    volume = _real("volume", volume)
    _check_grid(grid).check_volume(volume)
    with _h5_writer(path, grid.shape, lambda f, kw: _h5_volume_dataset(f, grid, kw), compression, compression_level,
                    attrs) as out:
        for start in range(0, grid.nz, 16):
            out.write(start, volume[start : start + 16])


@_names_damaged_file
def read_volume_h5(path):
    """Read ``(volume float32 (nz, ny, nx), VolumeGrid)`` from an HDF5 file.

    Without ``voxel_size_mm``/``origin_mm`` attributes the grid is ``None`` (e.g. files from
    other tools).
    """
    path = os.fspath(path)
    with _open_h5(path) as f:
        d = _dataset(f, path, "volume", 3, "(nz, ny, nx)")
        data = d[()].astype(np.float32, copy=False)
        grid = None
        if "voxel_size_mm" in d.attrs and "origin_mm" in d.attrs:
            try:
                grid = VolumeGrid(data.shape, tuple(d.attrs["voxel_size_mm"]), tuple(d.attrs["origin_mm"]))
            except ValueError as exc:
                raise ValueError(f"{path}: volume attributes: {exc}") from None
    return data, grid


@_names_damaged_file
def provenance_h5(path) -> dict:
    """The root attributes (provenance) of an HDF5 file written by this module."""
    with _open_h5(path) as f:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}


# -- TIFF and PNG -------------------------------------------------------------------------------
_TIFF_DESCRIPTION = 270


def write_tiff_stack(path, stack, *, metadata: dict | None = None, compression: str | None = None) -> None:
    """Write a 3-D array as a multi-page float32 TIFF (one page per ``stack[k]``).

    ``metadata`` (JSON-serialisable) goes into the first page's ImageDescription as
    ``{"cbct": metadata}``; ``compression``: None or ``"deflate"`` (lossless).
    """
    from PIL import Image

    stack = np.asarray(stack)
    if stack.ndim != 3 or 0 in stack.shape:
        raise ValueError(f"stack: expected a non-empty 3-D array (pages, rows, columns), got shape {stack.shape}")
    if compression not in (None, "deflate"):
        raise ValueError(f"compression: expected None or 'deflate', got {compression!r}")
    if compression is None:
        from .limits import check_free_disk

        check_free_disk(path, 4.0 * stack.size + 8192 * stack.shape[0])  # pixels and page headers
    description = json.dumps({"cbct": metadata or {}}, separators=(",", ":"))

    def page(k):
        im = Image.fromarray(np.ascontiguousarray(stack[k], dtype=np.float32))
        if k:  # pages after the first: no copy of the description (Pillow would repeat it)
            im.encoderinfo = {"tiffinfo": {}}
        return im

    save = {"format": "TIFF", "save_all": True, "tiffinfo": {_TIFF_DESCRIPTION: description}}
    if compression == "deflate":
        save["compression"] = "tiff_adobe_deflate"
    with atomic_path(path) as tmp:
        page(0).save(tmp, append_images=(page(k) for k in range(1, stack.shape[0])), **save)


def _open_tiff(path: str):
    """``PIL.Image.open(path)`` checked to be a TIFF; errors as :func:`_tiff_errors` (call it inside)."""
    from PIL import Image, UnidentifiedImageError

    try:
        im = Image.open(path)
    except UnidentifiedImageError:
        raise ValueError(f"{path}: not a TIFF image") from None
    if im.format != "TIFF":
        im.close()
        raise ValueError(f"{path}: not a TIFF image (found {im.format})")
    return im


def _check_tiff_pages(path: str, im) -> tuple[int, tuple[int, int]]:
    """``(pages, (columns, rows))`` of an open TIFF, with its pixel data bounded: a damaged or
    crafted header claiming more pixels than the host has memory for is refused."""
    from .limits import check_host_memory

    n = int(getattr(im, "n_frames", 1))
    size = tuple(int(x) for x in im.size)
    if n < 1 or min(size) < 1:
        raise ValueError(f"{path}: TIFF with {n} pages of {size[0]} x {size[1]} pixels, expected a non-empty stack")
    check_host_memory(f"{path}: {n} pages of {size[0]} x {size[1]} float32 pixels", 4.0 * n * size[0] * size[1],
                      "read it block by block (the streaming paths, --memory) or check the file")
    return n, size


def _description_metadata(im) -> dict:
    raw = im.tag_v2.get(_TIFF_DESCRIPTION) if hasattr(im, "tag_v2") else None
    if isinstance(raw, str) and raw.startswith('{"cbct"'):
        with contextlib.suppress(ValueError, KeyError, TypeError):
            return dict(json.loads(raw)["cbct"])
    return {}


def _tiff_metadata(path) -> dict:
    """The cbct metadata of a TIFF file's first page (without reading the pixels)."""
    path = _require_file(path)
    with _tiff_errors(path):
        with _open_tiff(path) as im:
            return _description_metadata(im)


@_names_damaged_file
def read_tiff_stack(path):
    """Read a multi-page greyscale TIFF as ``(float32 array (pages, rows, columns), metadata)``.

    ``metadata`` is the dict this module stored in the ImageDescription, or ``{}``.  Integer
    pages are converted to float32 exactly (up to 24-bit values); colour pages are an error,
    and so is a damaged file (a ``ValueError`` naming it, whatever Pillow raised).
    """
    path = _require_file(path)
    with _tiff_errors(path), _open_tiff(path) as im:
        metadata = _description_metadata(im)
        n, size = _check_tiff_pages(path, im)
        out = np.empty((n, size[1], size[0]), dtype=np.float32)
        for k in range(n):  # pages (slices or views), not pixels
            _read_tiff_page(path, im, k, size, out[k])
    return out, metadata


def _read_tiff_page(path: str, im, k: int, size, out) -> None:
    im.seek(k)
    if im.size != size:
        raise ValueError(f"{path}: page {k} is {im.size[0]}x{im.size[1]}, expected {size[0]}x{size[1]} like page 0")
    if im.mode not in ("F", "I", "I;16", "I;16B", "I;16L", "L"):
        raise ValueError(f"{path}: page {k} has pixel mode {im.mode}, expected greyscale")
    try:
        out[...] = np.asarray(im)
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 - Pillow's "broken data stream", a short page, a bad decoder
        raise ValueError(f"{path}: cannot read page {k} ({_first_line(exc)})") from None


def window_image(image, window=None, *, bits: int = 8) -> np.ndarray:
    """Map ``image`` to unsigned integers for display: ``window = (low, high)`` -> 0 .. 2**bits - 1.

    Values at or below ``low`` become 0, at or above ``high`` the maximum, linear in between
    (rounded to nearest).  ``window=None`` uses the finite minimum and maximum of the image;
    NaNs become 0.  ``bits`` is 8 or 16.
    """
    image = np.asarray(image, dtype=np.float64)
    if bits not in (8, 16):
        raise ValueError(f"bits: expected 8 or 16, got {bits}")
    finite = np.isfinite(image)
    if window is None:
        low, high = (float(image[finite].min()), float(image[finite].max())) if finite.any() else (0.0, 1.0)
    else:
        try:
            low, high = (float(x) for x in window)
        except (TypeError, ValueError):
            raise ValueError(f"window: expected (low, high), got {window!r}") from None
        if not (np.isfinite(low) and np.isfinite(high) and high > low):
            raise ValueError(f"window: expected finite low < high, got {window!r}")
    top = (1 << bits) - 1
    if high > low:
        scaled = (image - low) / (high - low)
    else:  # constant image
        scaled = np.zeros_like(image)
    scaled = np.where(finite, np.clip(scaled, 0.0, 1.0), 0.0)
    return np.rint(scaled * top).astype(np.uint8 if bits == 8 else np.uint16)


def write_png(path, image, window=None, *, bits: int = 8) -> None:
    """Write a 2-D image (e.g. one slice) as a greyscale PNG, windowed by :func:`window_image`."""
    import imageio.v3 as iio

    image = np.asarray(image)
    if image.ndim != 2 or 0 in image.shape:
        raise ValueError(f"image: expected a non-empty 2-D array, got shape {image.shape}")
    pixels = window_image(image, window, bits=bits)
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, pixels, extension=".png")


# -- by extension -------------------------------------------------------------------------------
def _real(name: str, array) -> np.ndarray:
    """``array`` as a numpy array of real numbers (bools, integers, floats): complex or object
    input would be cast to float32 with its imaginary part (or its meaning) lost."""
    array = np.asarray(array)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected real numbers (float32 is stored), got dtype {array.dtype}")
    return array


def _check_projections(projections, geometry: Geometry) -> None:
    _check_geometry(geometry)
    _real("projections", projections)
    if projections.ndim != 3 or projections.shape != (geometry.n_views, *geometry.shape):
        raise ValueError(
            f"projections: expected shape {(geometry.n_views, *geometry.shape)} (n_views, nv, nu) for the geometry, "
            f"got {projections.shape}"
        )


def _grid_metadata(grid: VolumeGrid) -> dict:
    return {"kind": "volume", "voxel_size_mm": list(grid.voxel_size_mm), "origin_mm": list(grid.origin_mm)}


def _geometry_metadata(geometry: Geometry) -> dict:
    return {"kind": "projections", "detector_shape": list(geometry.shape), "cone_vec": geometry.to_cone_vec().tolist()}


def _write_whole(path, stack, metadata: dict, open_writer, compression, attrs) -> None:
    """Write an in-memory 3-D ``stack`` (a volume or projections): a TIFF in one go (it is in
    memory already: no staging file), other formats through ``open_writer()`` in blocks of about
    ``_WRITE_BLOCK_BYTES`` along the first axis (bounded extra memory)."""
    if file_format(path) == "tiff":
        meta = metadata | ({"provenance": _json_provenance(attrs)} if attrs is not None else {})
        write_tiff_stack(path, stack, metadata=meta, compression="deflate" if compression else None)
        return
    with open_writer() as out:
        step = max(1, _WRITE_BLOCK_BYTES // max(1, stack[0].size * 4))
        for start in range(0, stack.shape[0], step):
            out.write(start, stack[start : start + step])


def write_volume(path, volume, grid: VolumeGrid, *, compression=None, attrs=None) -> None:
    """Write a volume in the format given by the extension (.raw/.vol, .h5/.hdf5, .tif/.tiff).

    raw: float32 little-endian ``(nz, ny, nx)``, and, when ``attrs`` is given, the sidecar
    ``<path>.json`` with the grid and provenance (:func:`write_sidecar`); HDF5: with grid and
    provenance ``attrs``; TIFF: one page per z slice, grid and provenance in the description;
    MetaImage/NRRD/NIfTI: the grid and the provenance in the header
    (:func:`cbct.volume_formats.write_itk_volume`).
    ``compression`` (``"gzip"``/True for HDF5, deflate for TIFF) is ignored for raw files.
    """
    volume = _real("volume", volume)
    _check_grid(grid).check_volume(volume)
    if file_format(path) == "itk":  # MetaImage / NRRD / NIfTI (the grid is in the header, provenance beside it)
        write_itk_volume(path, volume, grid, compression=bool(compression), provenance=_json_provenance(attrs))
        return
    _write_whole(path, volume, _grid_metadata(grid), lambda: volume_writer(path, grid, compression=compression, attrs=attrs),
                 compression, attrs)


class BlockWriter:
    """Takes an output array block by block along its first axis (z slabs, view chunks).

    ``write(start, block)`` stores ``block`` (``(k, *shape[1:])``, converted to float32) at
    ``[start : start + k]``.  Obtained from :func:`volume_writer` / :func:`projections_writer`
    (files, committed atomically when the ``with`` block ends without an error) or
    :func:`array_writer` (arrays, HDF5 datasets or a callable).
    """

    def __init__(self, shape, write, name: str = "output"):
        self.shape = tuple(int(n) for n in shape)
        self.name = name
        self._write = write
        self._written = np.zeros(self.shape[0], dtype=bool)  # which planes/views have been written

    def write(self, start: int, block) -> None:
        block = np.asarray(block)
        start = int(start)
        if block.ndim != len(self.shape) or block.shape[1:] != self.shape[1:] or not (
                0 <= start and start + block.shape[0] <= self.shape[0]):
            raise ValueError(f"{self.name}: block of shape {block.shape} at {start} does not fit an array of shape {self.shape}")
        self._write(start, np.ascontiguousarray(_real(self.name, block), dtype=np.float32))
        self._written[start : start + block.shape[0]] = True

    def check_complete(self) -> None:
        """Raise ``ValueError`` unless every plane (view) has been written: a file writer calls
        it before the file appears, so an incomplete file is never saved."""
        missing = np.flatnonzero(~self._written)
        if missing.size:
            raise ValueError(f"{self.name}: only {self.shape[0] - missing.size} of {self.shape[0]} planes were written "
                             f"(first missing: {int(missing[0])}); nothing was saved")


def array_writer(target, shape, name: str = "out") -> BlockWriter:
    """A :class:`BlockWriter` into an existing array-like ``target``: a float32 numpy array or
    writable ``np.memmap`` of ``shape``, an h5py dataset of ``shape``, or a callable
    ``target(start, block)``."""
    shape = tuple(int(n) for n in shape)
    if callable(target) and not hasattr(target, "shape"):
        return BlockWriter(shape, target, name)
    if not hasattr(target, "shape") or not hasattr(target, "__setitem__"):
        raise ValueError(f"{name}: expected a file name, an array, an h5py dataset or a callable, got {type(target).__name__}")
    if tuple(target.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(target.shape)}")
    if isinstance(target, np.ndarray):
        if target.dtype != np.float32:
            raise ValueError(f"{name}: expected a float32 array, got dtype {target.dtype}")
        if not target.flags.writeable:
            raise ValueError(f"{name}: the array is read-only")

    def write(start, block):
        target[start : start + block.shape[0]] = block

    return BlockWriter(shape, write, name)


@contextlib.contextmanager
def _raw_writer(path, shape, sidecar: tuple[dict, dict] | None = None):
    """A raw file written block by block; with ``sidecar = (info, attrs)`` also ``<path>.json``,
    the two committed as one unit (:func:`cbct.atomic.atomic_paths`): the sidecar is written
    completely before either file is renamed, and an old sidecar never sits beside new data."""
    row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * 4
    targets = (path,) if sidecar is None else (path, sidecar_path(path))
    with atomic_paths(*targets) as temporaries:
        with open(temporaries[0], "r+b") as f:
            try:
                f.truncate(row_bytes * shape[0])
            except OSError as exc:  # EFBIG, ENOSPC: name the output, not the temporary
                raise ValueError(f"{os.fspath(path)}: cannot make a file of {row_bytes * shape[0]} bytes "
                                 f"({exc.strerror or exc})") from None

            def write(start, block):
                f.seek(start * row_bytes)
                f.write(memoryview(np.ascontiguousarray(block, dtype=_RAW_DTYPE)).cast("B"))

            writer = BlockWriter(shape, write, os.fspath(path))
            yield writer
            writer.check_complete()
            f.flush()
            os.fsync(f.fileno())
        if sidecar is not None:
            with open(temporaries[1], "w", encoding="utf-8", newline="\n") as side:
                _dump_sidecar(side, *sidecar)
        else:
            _drop_stale_sidecar(path)


def _drop_stale_sidecar(path) -> None:
    """Remove a sidecar of this package beside a raw file about to be replaced without one: it
    would describe the old data."""
    if read_sidecar(path) is not None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(sidecar_path(path))


@contextlib.contextmanager
def _h5_writer(path, shape, create, compression, compression_level, attrs):
    h5py = _h5py()
    kw = _compression_kwargs(compression, compression_level)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        d = create(f, kw)

        def write(start, block):
            d[start : start + block.shape[0]] = block

        writer = BlockWriter(shape, write, os.fspath(path))
        yield writer
        writer.check_complete()
        for key, value in _provenance(attrs).items():
            f.attrs[key] = value


@contextlib.contextmanager
def _tiff_writer(path, shape, metadata, compression):
    """Blocks go to a hidden raw file beside ``path`` (so memory stays bounded), which becomes
    the TIFF stack when complete and is then removed."""
    path = _check_target(path)
    tmp = temporary_path(path, ".stage.raw")
    stack = None
    try:
        stack = np.memmap(tmp, dtype=_RAW_DTYPE, mode="w+", shape=tuple(shape))

        def write(start, block):
            stack[start : start + block.shape[0]] = block

        writer = BlockWriter(shape, write, path)
        yield writer
        writer.check_complete()
        stack.flush()
        write_tiff_stack(path, stack, metadata=metadata, compression=compression)
    finally:
        stack = None  # unmap before removing the staging file  # noqa: F841
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def check_output_space(path, shape, compression=None) -> None:
    """Refuse, before anything is written, an output the disk cannot hold: float32 ``shape``
    (uncompressed; a compressed file's size is unknown and not checked), twice that for a TIFF
    stack, which is staged in a raw file beside it."""
    from .limits import check_free_disk

    if compression:
        return
    nbytes = 4 * int(np.prod(shape, dtype=np.float64))
    check_free_disk(path, nbytes * (2 if file_format(path) in ("tiff", "itk") else 1))


@contextlib.contextmanager
def volume_writer(path, grid: VolumeGrid, *, compression=None, attrs=None):
    """Context manager for writing a volume file slab by slab; yields a :class:`BlockWriter`.

    The file (format by extension, as :func:`write_volume`) appears at ``path`` only when the
    block ends without an error; until then, and after an error or interrupt, ``path`` keeps
    its previous contents.  Memory stays bounded by the blocks written.
    """
    fmt = file_format(path)
    check_output_space(path, grid.shape, compression)
    if fmt == "raw":
        sidecar = None if attrs is None else (
            {"kind": "volume", "shape": list(grid.shape), "axes": "z, y, x", **_grid_metadata(grid)}, attrs)
        with _raw_writer(path, grid.shape, sidecar) as out:
            yield out
    elif fmt == "hdf5":
        with _h5_writer(path, grid.shape, lambda f, kw: _h5_volume_dataset(f, grid, kw),
                        "gzip" if compression else None, None, attrs) as out:
            yield out
    elif fmt == "itk":
        with _itk_writer(path, grid, compression, attrs) as out:
            yield out
    else:
        meta = _grid_metadata(grid)
        if attrs is not None:
            meta["provenance"] = _json_provenance(attrs)
        with _tiff_writer(path, grid.shape, meta, "deflate" if compression else None) as out:
            yield out


@contextlib.contextmanager
def _itk_writer(path, grid: VolumeGrid, compression, attrs=None):
    """Slabs staged in a hidden memory map beside ``path``, written as MetaImage/NRRD/NIfTI
    (:func:`cbct.volume_formats.write_itk_volume`, with the provenance ``attrs`` in the header)
    when complete."""
    path = _check_target(path)
    tmp = temporary_path(path, suffix=".stage.raw")
    stack = None
    try:
        stack = np.memmap(tmp, dtype=_RAW_DTYPE, mode="w+", shape=grid.shape)

        def write(start, block):
            stack[start : start + block.shape[0]] = block

        writer = BlockWriter(grid.shape, write, path)
        yield writer
        writer.check_complete()
        write_itk_volume(path, stack, grid, compression=bool(compression), provenance=_json_provenance(attrs))
    finally:
        stack = None  # unmap before removing the staging file  # noqa: F841
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _volumes_only(path, fmt: str) -> None:
    if fmt == "itk":
        raise ValueError(f"{os.fspath(path)}: {itk_extension(path)} files hold volumes; projections are read and written "
                         "as .raw, .h5 or .tif (or a folder of images)")


@contextlib.contextmanager
def projections_writer(path, geometry: Geometry, *, compression=None, attrs=None):
    """Context manager for writing a projections file view chunk by view chunk; yields a
    :class:`BlockWriter` of shape ``(n_views, nv, nu)``.  Atomic like :func:`volume_writer`."""
    fmt = file_format(path)
    _volumes_only(path, fmt)
    shape = (geometry.n_views, *geometry.shape)
    check_output_space(path, shape, compression)
    if fmt == "raw":
        sidecar = None if attrs is None else (
            {"shape": list(shape), "axes": "view, row (v), column (u)", **_geometry_metadata(geometry)}, attrs)
        with _raw_writer(path, shape, sidecar) as out:
            yield out
    elif fmt == "hdf5":
        with _h5_writer(path, shape, lambda f, kw: _h5_projections_dataset(f, geometry, kw),
                        "gzip" if compression else None, None, attrs) as out:
            yield out
    else:
        meta = _geometry_metadata(geometry)
        if attrs is not None:
            meta["provenance"] = _json_provenance(attrs)
        with _tiff_writer(path, shape, meta, "deflate" if compression else None) as out:
            yield out


@_names_damaged_file
def read_volume(path, grid: VolumeGrid | None = None):
    """Read a volume by extension; returns ``(volume float32 (nz, ny, nx), VolumeGrid | None)``.

    raw files need ``grid`` (their shape is not stored); for HDF5 and TIFF files with grid
    metadata the stored grid is returned, otherwise ``grid`` (if given) after a shape check.
    """
    path = os.fspath(path)
    fmt = file_format(path)
    if fmt == "raw":
        if grid is None:
            with open_volume_reader(path) as reader:  # the sidecar's grid, or a one-line error
                grid = reader.grid
        return read_raw(path, grid.shape), grid
    if fmt == "itk":
        volume, stored = read_itk_volume(path)
        if grid is not None and volume.shape != grid.shape:
            raise ValueError(f"{path}: volume has shape {volume.shape}, expected {grid.shape} (nz, ny, nx)")
        return volume, stored
    if fmt == "hdf5":
        volume, stored = read_volume_h5(path)
    else:
        volume, meta = read_tiff_stack(path)
        stored = None
        if meta.get("kind") == "volume":
            try:
                stored = VolumeGrid(volume.shape, tuple(meta["voxel_size_mm"]), tuple(meta["origin_mm"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{path}: bad grid metadata in the TIFF description ({exc})") from None
    if stored is None and grid is not None:
        if volume.shape != grid.shape:
            raise ValueError(f"{path}: volume has shape {volume.shape}, expected {grid.shape} (nz, ny, nx)")
        stored = grid
    return volume, stored


def write_projections(path, projections, geometry: Geometry, *, compression=None, attrs=None) -> None:
    """Write projections ``(n_views, nv, nu)`` by extension (.raw/.vol, .h5/.hdf5, .tif/.tiff).

    raw: float32 little-endian, plus the sidecar ``<path>.json`` (geometry, provenance) when
    ``attrs`` is given; HDF5 and TIFF store the geometry and provenance themselves.
    """
    projections = np.asarray(projections)
    _check_projections(projections, geometry)
    _volumes_only(path, file_format(path))
    _write_whole(path, projections, _geometry_metadata(geometry),
                 lambda: projections_writer(path, geometry, compression=compression, attrs=attrs), compression, attrs)


@_names_damaged_file
def read_projections(path, shape=None, *, mmap: bool = False):
    """Read projections by extension; returns ``(float32 (n_views, nv, nu), Geometry | None)``.

    raw files need ``shape = (n_views, nv, nu)`` (checked against the file size first) and may
    be memory-mapped; HDF5 and TIFF files return their stored geometry when present, and are
    checked against ``shape`` when it is given.
    """
    path = os.fspath(path)
    fmt = file_format(path)
    _volumes_only(path, fmt)
    if fmt == "raw":
        if shape is None:
            raise ValueError(f"{path}: raw projections need their shape (n_views, nv, nu) to be given")
        return read_raw(path, shape, mmap=mmap), None
    if fmt == "hdf5":
        with _open_h5(path) as f:
            has_geometry = "geometry" in f
        data, geometry = read_projections_h5(path, geometry=has_geometry)
    else:
        data, meta = read_tiff_stack(path)
        geometry = None
        if meta.get("kind") == "projections":
            try:
                geometry = Geometry.from_cone_vec(np.asarray(meta["cone_vec"], dtype=np.float64), tuple(meta["detector_shape"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{path}: bad geometry metadata in the TIFF description ({exc})") from None
    if shape is not None and data.shape != tuple(shape):
        raise ValueError(f"{path}: projections have shape {data.shape}, expected {tuple(shape)} (n_views, nv, nu)")
    return data, geometry


class BlockReader:
    """Reads a 3-D array block by block along its first axis (view chunks, z slabs).

    ``read(start, stop)`` returns a new C-contiguous float32 array ``[start:stop]``; only that
    block is in memory.  Attributes: ``shape``, ``name`` (for messages), ``geometry`` /
    ``grid`` when the file stores them (else None).  Use as a context manager or call
    :meth:`close`.  Obtain one from :func:`open_projections_reader` or
    :func:`open_volume_reader`.
    """

    def __init__(self, name: str, shape, read, close=None, geometry=None, grid=None):
        self.name = name
        self.shape = tuple(int(n) for n in shape)
        self._read = read
        self._close = close
        self.geometry = geometry
        self.grid = grid

    def read(self, start: int, stop: int) -> np.ndarray:
        start, stop = int(start), int(stop)
        if not 0 <= start < stop <= self.shape[0]:
            raise ValueError(f"{self.name}: cannot read [{start}:{stop}] of {self.shape[0]}")
        block = self._read(start, stop)
        if block.shape != (stop - start, *self.shape[1:]):
            raise ValueError(f"{self.name}: read {block.shape} at [{start}:{stop}], expected {(stop - start, *self.shape[1:])}"
                             " (file truncated or changed while reading?)")
        return np.ascontiguousarray(block, dtype=np.float32)

    def close(self) -> None:
        if self._close is not None:
            self._close()
            self._close = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _array_reader(name: str, array, shape, what: str) -> BlockReader:
    import h5py

    if isinstance(array, h5py.Dataset):
        if array.ndim != 3 or array.dtype.kind not in "fiu":
            raise ValueError(f"{name}: expected a 3-D numeric dataset {what}, got shape {array.shape} of {array.dtype}")
        dataset_name = f"{array.file.filename}: dataset {array.name!r}"

        def read_h5(a, b):
            try:
                return np.asarray(array[a:b], dtype=np.float32)
            except MemoryError:
                raise
            except Exception as exc:  # noqa: BLE001 - h5py's OSError, RuntimeError, KeyError on damaged data
                raise ValueError(f"{dataset_name}: cannot read [{a}:{b}] ({_first_line(exc)})") from None

        reader = BlockReader(dataset_name, array.shape, read_h5)
    else:
        try:
            a = np.asarray(array)
        except Exception:
            raise ValueError(f"{name}: expected an array {what}, got {type(array).__name__}") from None
        if a.ndim != 3 or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"{name}: expected a 3-D real-valued array {what}, got shape {a.shape} of {a.dtype}")
        reader = BlockReader(name, a.shape, lambda i, j: np.array(a[i:j], dtype=np.float32, copy=True))
    if shape is not None and reader.shape != tuple(shape):
        raise ValueError(f"{reader.name}: expected shape {tuple(shape)} {what}, got {reader.shape}")
    return reader


def _raw_reader(path: str, shape) -> BlockReader:
    shape = _shape_tuple(shape)
    expected = check_raw_size(path, shape, 4)
    row = int(np.prod(shape[1:], dtype=np.int64))
    f = open(path, "rb")

    def read(a, b):
        f.seek(a * row * 4)
        data = np.fromfile(f, dtype=_RAW_DTYPE, count=(b - a) * row)
        if data.size != (b - a) * row:
            raise ValueError(f"{path}: file ended after {f.tell()} bytes, expected {expected} (truncated while reading?)")
        return data.reshape((b - a, *shape[1:])).astype(np.float32, copy=False)

    return BlockReader(path, shape, read, f.close)


def _h5_reader(path: str, dataset: str, what: str) -> tuple[BlockReader, object]:
    f = _open_h5(path)
    try:
        d = _dataset(f, path, dataset, 3, what)
        reader = _array_reader(path, d, None, what)
    except BaseException:
        f.close()
        raise
    reader._close = f.close
    return reader, f


def _tiff_reader(path: str) -> tuple[BlockReader, dict]:
    with _tiff_errors(path):
        im = _open_tiff(path)
        try:
            metadata = _description_metadata(im)
            n = int(getattr(im, "n_frames", 1))
            size = tuple(int(x) for x in im.size)
            if n < 1 or min(size) < 1:
                raise ValueError(f"{path}: TIFF with {n} pages of {size[0]} x {size[1]} pixels, expected a non-empty stack")
        except BaseException:
            im.close()
            raise

    def read(a, b):
        out = np.empty((b - a, size[1], size[0]), dtype=np.float32)
        with _tiff_errors(path):
            for k in range(a, b):  # pages (slices or views), not pixels
                _read_tiff_page(path, im, k, size, out[k - a])
        return out

    return BlockReader(path, (n, size[1], size[0]), read, im.close), metadata


@_names_damaged_file
def open_projections_reader(source, shape=None) -> BlockReader:
    """A :class:`BlockReader` of projections ``(n_views, nv, nu)`` from a file or an array.

    ``source``: a file name (raw ``.raw``/``.vol`` float32 LE -- needs ``shape``, or a sidecar
    ``<file>.json`` -- checked against the file size before reading; HDF5 dataset
    ``projections``; a TIFF stack, one page per view), a numpy array or ``np.memmap``, or an
    h5py dataset.  ``shape``, when given, must match.  Files stay open until ``close()``.
    """
    what = "(n_views, nv, nu)"
    if not isinstance(source, (str, os.PathLike)):
        return _array_reader("projections", source, shape, what)
    path = _require_file(source)
    fmt = file_format(path)
    _volumes_only(path, fmt)
    if fmt == "raw":
        if shape is None:
            info = read_sidecar(path)
            if info is None or "shape" not in info:
                raise ValueError(f"{path}: raw projections need their shape (n_views, nv, nu) to be given")
            shape = info["shape"]
        return _raw_reader(path, shape)
    if fmt == "hdf5":
        reader, f = _h5_reader(path, "projections", what)
        if "geometry" in f:
            try:
                reader.geometry = _read_geometry_h5(f, path)
            except BaseException:
                reader.close()
                raise
    else:
        reader, meta = _tiff_reader(path)
        if meta.get("kind") == "projections":
            try:
                reader.geometry = Geometry.from_cone_vec(np.asarray(meta["cone_vec"], dtype=np.float64),
                                                         tuple(meta["detector_shape"]))
            except (KeyError, TypeError, ValueError) as exc:
                reader.close()
                raise ValueError(f"{path}: bad geometry metadata in the TIFF description ({exc})") from None
    if shape is not None and reader.shape != tuple(shape):
        reader.close()
        raise ValueError(f"{path}: projections have shape {reader.shape}, expected {tuple(shape)} (n_views, nv, nu)")
    return reader


@_names_damaged_file
def open_volume_reader(source, grid: VolumeGrid | None = None) -> BlockReader:
    """A :class:`BlockReader` of a volume ``(nz, ny, nx)`` (z slabs) from a file or an array.

    ``source`` as for :func:`open_projections_reader` (HDF5 dataset ``volume``; TIFF pages are
    z slices; raw needs ``grid`` or a sidecar).  ``reader.grid`` is the stored grid (HDF5 and
    TIFF written by this package, raw sidecars), else ``grid``; a given ``grid`` must match the
    stored shape.
    """
    what = "(nz, ny, nx)"
    if not isinstance(source, (str, os.PathLike)):
        reader = _array_reader("volume", source, None if grid is None else grid.shape, what)
        reader.grid = grid
        return reader
    path = _require_file(source)
    fmt = file_format(path)
    stored = None
    if fmt == "itk":  # the libraries read whole files; slabs then come from memory
        volume, stored = read_itk_volume(path)
        if grid is not None and volume.shape != grid.shape:
            raise ValueError(f"{path}: volume has shape {volume.shape}, expected {grid.shape} (nz, ny, nx)")
        reader = _array_reader(path, volume, None, what)
        reader.grid = stored
        return reader
    if fmt == "raw":
        info = read_sidecar(path) if grid is None else None
        if grid is None:
            if info is None or info.get("kind") != "volume":
                raise ValueError(f"{path}: a raw volume needs its grid (shape) to be given")
            try:
                stored = VolumeGrid(tuple(info["shape"]), tuple(info["voxel_size_mm"]), tuple(info["origin_mm"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{sidecar_path(path)}: bad grid ({exc})") from None
        reader = _raw_reader(path, (grid or stored).shape)
    elif fmt == "hdf5":
        reader, f = _h5_reader(path, "volume", what)
        d = f["volume"]
        if "voxel_size_mm" in d.attrs and "origin_mm" in d.attrs:
            try:
                stored = VolumeGrid(reader.shape, tuple(d.attrs["voxel_size_mm"]), tuple(d.attrs["origin_mm"]))
            except (ValueError, TypeError) as exc:
                reader.close()
                raise ValueError(f"{path}: volume attributes: {exc}") from None
    else:
        reader, meta = _tiff_reader(path)
        if meta.get("kind") == "volume":
            try:
                stored = VolumeGrid(reader.shape, tuple(meta["voxel_size_mm"]), tuple(meta["origin_mm"]))
            except (KeyError, TypeError, ValueError) as exc:
                reader.close()
                raise ValueError(f"{path}: bad grid metadata in the TIFF description ({exc})") from None
    if stored is None and grid is not None and reader.shape != grid.shape:
        reader.close()
        raise ValueError(f"{path}: volume has shape {reader.shape}, expected {grid.shape} (nz, ny, nx)")
    reader.grid = stored if stored is not None else grid
    return reader


@_names_damaged_file
def projections_file_geometry(path) -> Geometry | None:
    """The geometry stored in an HDF5 or TIFF projections file (None for raw or when absent),
    read without the projection data."""
    path = _require_file(path)
    fmt = file_format(path)
    _volumes_only(path, fmt)
    if fmt == "raw":
        return None
    if fmt == "hdf5":
        with _open_h5(path) as f:
            return _read_geometry_h5(f, path) if "geometry" in f else None
    meta = _tiff_metadata(path)
    if meta.get("kind") != "projections":
        return None
    try:
        return Geometry.from_cone_vec(np.asarray(meta["cone_vec"], dtype=np.float64), tuple(meta["detector_shape"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad geometry metadata in the TIFF description ({exc})") from None


@_names_damaged_file
def projections_file_shape(path) -> tuple[int, ...] | None:
    """Shape stored in an HDF5 or TIFF projections file without reading the data (None for raw)."""
    return _stored_shape(path, "projections")


@_names_damaged_file
def volume_file_shape(path) -> tuple[int, ...] | None:
    """Shape stored in an HDF5 or TIFF volume file without reading the data (None for raw)."""
    return _stored_shape(path, "volume")


def _stored_shape(path, dataset: str):
    path = _require_file(path)
    fmt = file_format(path)
    if fmt == "raw":
        return None
    if fmt == "itk":
        if dataset != "volume":
            _volumes_only(path, fmt)
        return itk_volume_shape(path)
    if fmt == "hdf5":
        with _open_h5(path) as f:
            return tuple(_dataset(f, path, dataset, 3, "a 3-D array").shape)
    with _tiff_errors(path), _open_tiff(path) as im:
        n, size = int(getattr(im, "n_frames", 1)), tuple(int(x) for x in im.size)
    if n < 1 or min(size) < 1:
        raise ValueError(f"{path}: TIFF with {n} pages of {size[0]} x {size[1]} pixels, expected a non-empty stack")
    return (n, size[1], size[0])
