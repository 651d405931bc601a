"""Projection files as scanners write them: a folder of per-view TIFF/PNG images, BigTIFF
stacks, NeXus/DXchange HDF5.  Every reader is a :class:`cbct.io.BlockReader` that reads only the
views asked for, so stacks larger than memory stream view by view.

* **Image series**: a folder (every ``.tif``/``.tiff``/``.png`` in it) or a glob pattern
  (``scan/proj_*.tif``), in *natural* order (``p2`` before ``p10``).  Every file's header is
  read when the series is opened: all images must have the size of the first, and where the
  names are numbered a gap in the numbering is reported as a missing file.  TIFFs are read
  with ``tifffile`` (extra ``formats``), PNGs with ImageIO.
* **BigTIFF** stacks (past 4 GiB, which Pillow's classic TIFF cannot hold): ``tifffile``, one
  page per view.
* **DXchange** (the NeXus-derived layout of tomography beamlines, read with h5py):
  ``/exchange/data`` ``(n_views, nv, nu)`` counts, ``/exchange/data_white`` and
  ``/exchange/data_dark`` ``(k, nv, nu)`` flat and dark frames, ``/exchange/theta`` the view
  angles (degrees, as DXchange stores them).  A back-projector config can take its circular
  geometry's angles from ``theta`` (``input file angles:`` naming the DXchange file,
  :func:`read_dxchange_theta`); a config whose angles come from another file is checked
  against ``theta`` (:func:`check_dxchange_theta`: the same count, each angle within
  :data:`THETA_TOLERANCE_DEG`), and a mismatch is refused.  ``theta`` is read in the config's
  convention (the source at ``SID (cos theta, sin theta, 0)``, :func:`cbct.circular_geometry`).
"""

from __future__ import annotations

import glob
import os
import re

import numpy as np

from .io import BlockReader, _file_errors, _first_line, open_projections_reader

__all__ = ["is_image_series", "series_files", "open_series_reader", "is_bigtiff", "open_bigtiff_reader",
           "is_dxchange", "open_dxchange_reader", "read_dxchange_fields", "read_dxchange_theta",
           "check_dxchange_theta", "THETA_TOLERANCE_DEG", "open_scan_reader", "scan_shape",
           "read_image"]

IMAGE_EXTENSIONS = (".tif", ".tiff", ".png")
#: how far (degrees) an angle of a config's angles file may be from the DXchange file's
#: ``/exchange/theta``: angles written with two decimals pass, a different scan does not
#: (0.01 deg moves a point 100 mm from the axis by 17 um, far below a detector pixel)
THETA_TOLERANCE_DEG = 0.01
_GLOB_CHARS = re.compile(r"[*?\[]")


def _tifffile():
    try:
        import tifffile
    except ImportError:
        raise ValueError("reading TIFF image series and BigTIFF stacks needs tifffile (pip install 'robotic-cbct[formats]')") from None
    return tifffile


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", os.path.basename(name))]


def is_image_series(spec) -> bool:
    """True for a folder or a glob pattern (``*``, ``?`` or ``[`` in the name)."""
    spec = os.fspath(spec)
    return os.path.isdir(spec) or bool(_GLOB_CHARS.search(os.path.basename(spec)))


def series_files(spec) -> list[str]:
    """The image files of a folder or glob pattern, naturally sorted; ``ValueError`` if none, if
    a match is not a TIFF/PNG image, or if a numbered series has a gap (a missing file)."""
    spec = os.fspath(spec)
    if os.path.isdir(spec):
        files = [os.path.join(spec, f) for f in os.listdir(spec) if f.lower().endswith(IMAGE_EXTENSIONS)
                 and not f.startswith(".")]
        where = f"{spec}: folder"
    else:
        folder = os.path.dirname(spec) or "."
        if not os.path.isdir(folder):
            raise ValueError(f"{spec}: folder {folder} does not exist")
        files = [f for f in glob.glob(spec) if os.path.isfile(f)]
        where = f"{spec}: pattern"
        other = [f for f in files if not f.lower().endswith(IMAGE_EXTENSIONS)]
        if other:
            raise ValueError(f"{where} matches {os.path.basename(other[0])}, expected only {', '.join(IMAGE_EXTENSIONS)} images")
    if not files:
        raise ValueError(f"{where} holds no {'/'.join(IMAGE_EXTENSIONS)} images")
    files.sort(key=_natural_key)
    # numbered names (the last number in each): a gap is a missing view
    numbers = [re.findall(r"\d+", os.path.splitext(os.path.basename(f))[0]) for f in files]
    if all(numbers) and len(files) > 1:
        stems = [re.sub(r"\d+(?=\D*$)", "#", os.path.splitext(os.path.basename(f))[0]) for f in files]
        last = np.array([int(n[-1]) for n in numbers])
        if len(set(stems)) == 1 and np.all(np.diff(last) >= 1):
            gaps = np.flatnonzero(np.diff(last) > 1)
            if gaps.size:
                k = int(gaps[0])
                raise ValueError(f"{where}: number {last[k] + 1} is missing between {os.path.basename(files[k])} and "
                                 f"{os.path.basename(files[k + 1])} ({int((np.diff(last) - 1).sum())} missing in all); "
                                 "expected one image per view")
    return files


def _image_shape(path: str) -> tuple[int, int]:
    with _file_errors(path, library_value_errors=True):
        if path.lower().endswith(".png"):
            from PIL import Image

            with Image.open(path) as im:
                if im.mode not in ("L", "I", "I;16", "I;16B", "F"):
                    raise ValueError(f"{path}: PNG of mode {im.mode}, expected greyscale")
                return int(im.size[1]), int(im.size[0])
        with _tifffile().TiffFile(path) as tif:
            page = tif.pages[0]
            shape = tuple(int(x) for x in page.shape)
            if len(shape) != 2:
                raise ValueError(f"{path}: image of shape {shape}, expected a greyscale image (rows, columns)")
            return shape


def read_image(path) -> np.ndarray:
    """One greyscale image (first page of a TIFF) as float32 ``(rows, columns)``."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: file does not exist")
    with _file_errors(path, library_value_errors=True):
        if path.lower().endswith(".png"):
            import imageio.v3 as iio

            a = np.asarray(iio.imread(path))
        else:
            a = np.asarray(_tifffile().imread(path, key=0))
    if a.ndim != 2:
        raise ValueError(f"{path}: image of shape {a.shape}, expected a greyscale image (rows, columns)")
    return a.astype(np.float32)


def open_series_reader(spec, shape=None) -> BlockReader:
    """A reader of the images of a folder or glob pattern, one view per file, checked on opening
    (every header read): sizes must agree, and ``shape = (n_views, nv, nu)`` when given."""
    spec = os.fspath(spec)
    files = series_files(spec)
    sizes = [_image_shape(f) for f in files]
    for f, s in zip(files, sizes):
        if s != sizes[0]:
            raise ValueError(f"{f}: image of {s[0]} x {s[1]} (rows x columns), expected {sizes[0][0]} x {sizes[0][1]} "
                             f"like {os.path.basename(files[0])}")
    full = (len(files), *sizes[0])
    if shape is not None and tuple(shape) != full:
        expected = tuple(shape)
        if expected[0] != full[0]:
            raise ValueError(f"{spec}: {full[0]} images, expected {expected[0]} (number of projections)")
        raise ValueError(f"{spec}: images of {full[1]} x {full[2]} (rows x columns), expected {expected[1]} x {expected[2]}")

    def read(a, b):
        out = np.empty((b - a, *full[1:]), np.float32)
        for k in range(a, b):  # files (views), not pixels
            out[k - a] = read_image(files[k])
        return out

    reader = BlockReader(spec, full, read)
    reader.files = files
    return reader


def is_bigtiff(path) -> bool:
    """True if the file starts with a BigTIFF header."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        return False
    return head in (b"II\x2b\x00", b"MM\x00\x2b")


def open_bigtiff_reader(path, shape=None) -> BlockReader:
    """A reader of a (Big)TIFF stack, one page per view, with tifffile (pages read on demand)."""
    path = os.fspath(path)
    with _file_errors(path, library_value_errors=True):
        tif = _tifffile().TiffFile(path)
        pages = tif.pages
        first = tuple(int(x) for x in pages[0].shape)
        n = len(pages)
    if len(first) != 2:
        tif.close()
        raise ValueError(f"{path}: pages of shape {first}, expected greyscale (rows, columns)")
    full = (n, *first)
    if shape is not None and tuple(shape) != full:
        tif.close()
        raise ValueError(f"{path}: projections have shape {full}, expected {tuple(shape)} (n_views, nv, nu)")

    def read(a, b):
        out = np.empty((b - a, *first), np.float32)
        with _file_errors(path, library_value_errors=True):
            for k in range(a, b):  # pages (views), not pixels
                page = tif.pages[k]
                if tuple(page.shape) != first:
                    raise ValueError(f"{path}: page {k} has shape {tuple(page.shape)}, expected {first} like page 0")
                out[k - a] = page.asarray()
        return out

    return BlockReader(path, full, read, tif.close)


def is_dxchange(path) -> bool:
    """True for an HDF5 file with an ``/exchange/data`` dataset."""
    path = os.fspath(path)
    if not path.lower().endswith((".h5", ".hdf5", ".hdf", ".nxs")) or not os.path.isfile(path):
        return False
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return isinstance(f.get("exchange/data"), h5py.Dataset)
    except OSError:
        return False


def open_dxchange_reader(path, shape=None) -> BlockReader:
    """A reader of ``/exchange/data`` (counts, ``(n_views, nv, nu)``) of a DXchange file."""
    import h5py

    path = os.fspath(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{path}: not an HDF5 file ({_first_line(exc)})") from None
    d = f.get("exchange/data")
    if not isinstance(d, h5py.Dataset) or d.ndim != 3:
        f.close()
        raise ValueError(f"{path}: no 3-D dataset /exchange/data (expected DXchange counts (n_views, rows, columns))")
    reader = open_projections_reader(d, shape)
    reader.name = f"{path}: /exchange/data"
    reader._close = f.close
    return reader


def read_dxchange_fields(path) -> dict:
    """``{"flat": (k, nv, nu) | None, "dark": ... | None, "theta_deg": (n,) | None}`` of a DXchange file."""
    import h5py

    path = os.fspath(path)
    out = {}
    with _file_errors(path), h5py.File(path, "r") as f:
        for key, name in (("flat", "exchange/data_white"), ("dark", "exchange/data_dark"), ("theta_deg", "exchange/theta")):
            d = f.get(name)
            out[key] = None if d is None else np.asarray(d[()], dtype=np.float64)
    return out


def read_dxchange_theta(path, expected_count: int | None = None) -> np.ndarray:
    """``/exchange/theta`` of a DXchange file: one view angle per projection, float64 degrees.

    A missing dataset, one that is not 1-D, non-finite angles or a count other than
    ``expected_count`` (when given) are one-line ``ValueError``s naming the file and dataset."""
    path = os.fspath(path)
    theta = read_dxchange_fields(path)["theta_deg"]
    where = f"{path}: /exchange/theta"
    if theta is None:
        raise ValueError(f"{path}: no dataset /exchange/theta (the view angles in degrees)")
    if theta.ndim != 1 or theta.size == 0:
        raise ValueError(f"{where}: expected one angle in degrees per projection (a 1-D dataset), got shape "
                         f"{theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ValueError(f"{where}: angle {int(np.flatnonzero(~np.isfinite(theta))[0])} is not finite")
    if expected_count is not None and theta.size != int(expected_count):
        raise ValueError(f"{where} holds {theta.size} angles, expected {int(expected_count)} (one per projection)")
    return theta


def check_dxchange_theta(path, angles_deg, angles_source: str, tolerance_deg: float = THETA_TOLERANCE_DEG) -> None:
    """Refuse a DXchange file whose ``/exchange/theta`` disagrees with the geometry's angles.

    ``angles_deg``: the circular geometry's view angles (degrees, e.g. from ``angles_source``,
    the angles file).  Nothing is checked when the file has no ``theta``.  Angles are compared
    modulo 360; a different count or an angle more than ``tolerance_deg`` away is a one-line
    ``ValueError`` naming the file, the dataset, the first differing view and the fix."""
    path = os.fspath(path)
    if read_dxchange_fields(path)["theta_deg"] is None:
        return
    theta = read_dxchange_theta(path)
    angles = np.asarray(angles_deg, dtype=np.float64).ravel()
    use = f"give 'input file angles: {os.path.basename(path)}' to take the file's angles"
    if theta.size != angles.size:
        raise ValueError(f"{path}: /exchange/theta holds {theta.size} angles, but {angles_source} gives {angles.size}; "
                         f"{use}")
    diff = np.abs((theta - angles + 180.0) % 360.0 - 180.0)
    bad = np.flatnonzero(diff > tolerance_deg)
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"{path}: /exchange/theta differs from {angles_source} at {bad.size} of {theta.size} views, "
                         f"first at view {k} ({theta[k]:.6g} vs {angles[k]:.6g} degrees, tolerance {tolerance_deg:g}); "
                         f"{use}, or correct the angles file")


def open_scan_reader(spec, shape=None) -> BlockReader:
    """The reader for any projection source: an image series (folder or glob), a DXchange
    file, a BigTIFF stack, or whatever :func:`cbct.io.open_projections_reader` reads."""
    if not isinstance(spec, (str, os.PathLike)):
        return open_projections_reader(spec, shape)
    spec = os.fspath(spec)
    if is_image_series(spec):
        return open_series_reader(spec, shape)
    if is_dxchange(spec):
        return open_dxchange_reader(spec, shape)
    if spec.lower().endswith((".tif", ".tiff")) and is_bigtiff(spec):
        return open_bigtiff_reader(spec, shape)
    return open_projections_reader(spec, shape)


def scan_shape(spec) -> tuple[int, int, int] | None:
    """``(n_views, nv, nu)`` of a projection source from its headers (None: raw, shape not stored)."""
    spec = os.fspath(spec)
    if is_image_series(spec) or is_dxchange(spec) or (spec.lower().endswith((".tif", ".tiff")) and is_bigtiff(spec)):
        with open_scan_reader(spec) as reader:
            return reader.shape
    from .io import file_format, projections_file_shape

    return None if file_format(spec) == "raw" else projections_file_shape(spec)


def read_field(spec, what: str) -> np.ndarray:
    """A flat/dark field or a mask: one image or a stack, from any projection source or a PNG, float64."""
    spec = os.fspath(spec)
    if not is_image_series(spec) and spec.lower().endswith(".png"):
        return read_image(spec).astype(np.float64)
    if not is_image_series(spec) and not os.path.exists(spec):
        raise ValueError(f"{spec}: {what} file does not exist")
    if not is_image_series(spec) and spec.lower().endswith((".raw", ".vol")):
        raise ValueError(f"{spec}: a raw {what} has no stored shape; give it as TIFF, PNG or HDF5")
    with open_scan_reader(spec) as reader:
        return reader.read(0, reader.shape[0]).astype(np.float64)
