"""Volumes for ITK, 3D Slicer and the neuroimaging tools: MetaImage, NRRD and NIfTI.

The physical position of every voxel is the one of :class:`cbct.VolumeGrid`: our world
frame is ITK's physical frame (LPS), ``origin`` = the centre of voxel ``[0, 0, 0]`` =
``VolumeGrid.origin_mm``, ``spacing`` = ``(dx, dy, dz)``, identity direction; the array is
``(nz, ny, nx)`` as ITK's NumPy view.

========================  ==========================  ===========================================
extension                 library (why)               stored as
========================  ==========================  ===========================================
``.nrrd``                 pynrrd (pure Python,        ``space: left-posterior-superior``,
                          0.2 MB, the format's        ``space directions`` = diag(dx, dy, dz),
                          reference Python reader)    ``space origin`` = origin, raw or gzip
``.nii``, ``.nii.gz``     nibabel (13 MB, the         RAS as ITK writes it: affine
                          standard NIfTI library)     diag(-dx, -dy, dz) + (-x0, -y0, z0),
                                                      qform and sform codes 1 (scanner), mm
``.mha``, ``.mhd``        SimpleITK (ITK itself;      ITK's own MetaImage writer (``.mhd`` with
                          ~250 MB installed, so its   its ``.raw``/``.zraw`` data file beside it)
                          own extra ``itk``)
========================  ==========================  ===========================================

Provenance (what :mod:`cbct.io` writers pass: the package and Warp versions, the time, and from
the command line the command, its arguments, the config text and file, the geometry as
understood and the device) is one line of ASCII JSON under the key ``cbct_provenance``, stored
where each format keeps text that ITK reads and otherwise leaves alone:

* NRRD: the key/value pair ``cbct_provenance:=...`` (backslashes escaped as the NRRD spec asks,
  so ITK's reader gives back the JSON), and the standard ``content`` field a one-line summary;
* NIfTI: a header extension of code 6 (``NIFTI_ECODE_COMMENT``) holding the JSON, and the
  80-byte ``descrip`` field the summary (truncated to 79 characters);
* MetaImage: the extra header field ``cbct_provenance = ...``, which ITK's MetaImage reader keeps
  in the image's metadata dictionary.  MetaIO cannot read header lines much past 32 KB, so the
  longest entries (the config text first) are replaced by a note of their length until the line
  fits 30 000 characters.

:func:`read_itk_provenance` reads the record back (``dict`` or None).

ITK reads our NIfTI files back with the same LPS coordinates (it converts RAS to LPS); nibabel
shows x and y negated, as for any ITK-written NIfTI.  Reading accepts axis-aligned files whose
direction flips axes (RAS-stored NRRD, NIfTI of other tools): the array is flipped so the
direction becomes identity and the origin moved to the new voxel ``[0, 0, 0]``; oblique or
axis-permuting directions are refused (a ``VolumeGrid`` has no rotation).

Writes are atomic (temporary files in the target folder, renamed when complete; for ``.mhd``
the data file first, then the header).  The whole volume is in memory while a file is written
or read (the libraries take arrays); :func:`cbct.io.volume_writer` stages slabs in a memory map.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile

import numpy as np

from .atomic import _check_target, remove_stale_temporaries, temporary_path
from .geometry import VolumeGrid

__all__ = ["ITK_EXTENSIONS", "itk_extension", "write_itk_volume", "read_itk_volume", "itk_volume_shape",
           "read_itk_provenance", "PROVENANCE_KEY"]

ITK_EXTENSIONS = (".nii.gz", ".nrrd", ".nii", ".mha", ".mhd")
_NEEDS = {"nrrd": ("nrrd", "pynrrd"), "nifti": ("nibabel", "nibabel"), "meta": ("SimpleITK", "SimpleITK")}
_EXTRA = {"nrrd": "formats", "nifti": "formats", "meta": "itk"}
#: the header key (NRRD key/value, MetaImage field) of the provenance record
PROVENANCE_KEY = "cbct_provenance"
_NIFTI_COMMENT = 6  # NIFTI_ECODE_COMMENT: free text, ignored by readers that do not know it
# MetaIO (ITK's MetaImage library) fails on header lines past ~32 KB (a 40 000-character field
# made SimpleITK 2.6 refuse the file); 30 000 leaves room for the key
_META_FIELD_LIMIT = 30000


def itk_extension(path) -> str | None:
    """The ITK-format extension of ``path`` (lower case, ``.nii.gz`` whole), or None."""
    name = os.fspath(path).lower()
    for ext in ITK_EXTENSIONS:
        if name.endswith(ext):
            return ext
    return None


def _kind(path) -> str:
    ext = itk_extension(path)
    if ext is None:
        raise ValueError(f"{path}: not a MetaImage/NRRD/NIfTI name (expected one of {', '.join(ITK_EXTENSIONS)})")
    return {".nrrd": "nrrd", ".nii": "nifti", ".nii.gz": "nifti", ".mha": "meta", ".mhd": "meta"}[ext]


def _library(path, kind: str):
    module, dist = _NEEDS[kind]
    try:
        return __import__(module)
    except ImportError:
        raise ValueError(f"{path}: {itk_extension(path)} files need {dist} (pip install 'robotic-cbct[{_EXTRA[kind]}]')") from None


@contextlib.contextmanager
def _library_errors(path):
    """What a library raises on a damaged or inconsistent file: one ValueError naming it."""
    try:
        yield
    except ValueError as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if text.startswith(os.fspath(path)):
            raise
        raise ValueError(f"{path}: damaged or inconsistent file ({text})") from None
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 - pynrrd/nibabel/SimpleITK errors on damaged files
        text = str(exc).strip().splitlines()
        detail = next((t.strip() for t in text if t.strip() and not t.startswith(("/", " "))), type(exc).__name__)
        raise ValueError(f"{path}: damaged or inconsistent file ({type(exc).__name__}: {detail[:200]})") from None


# -- provenance -----------------------------------------------------------------------------------

def _provenance_json(provenance: dict, limit: int | None = None) -> str:
    """The record as one line of ASCII JSON (sorted keys); beyond ``limit`` characters the
    longest text entries are replaced, one at a time, by a note of their length."""
    record = dict(provenance)
    text = json.dumps(record, sort_keys=True, default=str)  # ASCII: other characters as \uXXXX
    while limit is not None and len(text) > limit:
        long = [k for k, v in record.items() if isinstance(v, str) and not v.startswith("(omitted:")]
        if not long:
            break
        key = max(long, key=lambda k: len(record[k]))
        record[key] = f"(omitted: {len(record[key])} characters, past the header's field limit)"
        text = json.dumps(record, sort_keys=True, default=str)
    return text


def _provenance_summary(provenance: dict) -> str:
    """One short ASCII line: ``cbct 0.1.0, cbct backproject scan.cfg, 2026-12-20T00:10:00``."""
    parts = [f"cbct {provenance.get('cbct_version', '?')}"]
    command = str(provenance.get("command", ""))
    config = os.path.basename(str(provenance.get("config_file", "")))
    if command:
        parts.append(f"{command} {config}".strip())
    if provenance.get("created_utc"):
        parts.append(str(provenance["created_utc"])[:19])
    return ", ".join(parts).encode("ascii", "replace").decode("ascii")


def _nrrd_escape(text: str) -> str:
    """NRRD key/value escaping: backslash and newline as ``\\\\`` and ``\\n``."""
    return text.replace("\\", "\\\\").replace("\n", "\\n")


def _nrrd_unescape(text: str) -> str:
    return re.sub(r"\\(\\|n)", lambda m: "\\" if m.group(1) == "\\" else "\n", text)


def read_itk_provenance(path) -> dict | None:
    """The provenance record cbct wrote into a MetaImage/NRRD/NIfTI header, or None when the
    file has none (``ValueError`` naming the file for a record that is not JSON)."""
    path = os.fspath(path)
    kind = _kind(path)
    lib = _library(path, kind)
    with _library_errors(path):
        if kind == "nrrd":
            text = lib.read_header(path).get(PROVENANCE_KEY)
            text = None if text is None else _nrrd_unescape(str(text))
        elif kind == "nifti":
            comments = [e.get_content() for e in lib.load(path).header.extensions if e.get_code() == _NIFTI_COMMENT]
            ours = [c for c in comments if c.lstrip().startswith(b"{") and b'"cbct_version"' in c]
            text = ours[0].decode("ascii", "replace") if ours else None
        else:
            reader = lib.ImageFileReader()
            reader.SetFileName(path)
            reader.ReadImageInformation()
            text = reader.GetMetaData(PROVENANCE_KEY) if reader.HasMetaDataKey(PROVENANCE_KEY) else None
    if text is None:
        return None
    try:
        record = json.loads(text)
    except ValueError:
        raise ValueError(f"{path}: the {PROVENANCE_KEY} header entry is not JSON") from None
    if not isinstance(record, dict):
        raise ValueError(f"{path}: the {PROVENANCE_KEY} header entry is not a JSON object")
    return record


# -- writing --------------------------------------------------------------------------------------

def write_itk_volume(path, volume, grid: VolumeGrid, *, compression: bool = False,
                     provenance: dict | None = None) -> None:
    """Write ``volume`` ``(nz, ny, nx)`` on ``grid`` as ``.mha``/``.mhd``/``.nrrd``/``.nii``/``.nii.gz``
    (float32; ``compression``: gzip for NRRD and MetaImage; ``.nii.gz`` is always compressed).
    ``provenance``: a flat record of JSON-able values (:func:`cbct.provenance.provenance_record`)
    stored in the header as the module docstring says."""
    path = _check_target(path)
    kind = _kind(path)
    lib = _library(path, kind)
    volume = np.ascontiguousarray(volume, dtype=np.float32)
    grid.check_volume(volume)
    spacing = np.asarray(grid.voxel_size_mm, dtype=np.float64)
    origin = np.asarray(grid.origin_mm, dtype=np.float64)
    if kind == "meta" and path.lower().endswith(".mhd"):
        _write_mhd(path, lib, volume, spacing, origin, compression, provenance)
        return
    ext = itk_extension(path)
    tmp = temporary_path(path, suffix=ext)
    try:
        if kind == "nrrd":
            header = {"type": "float", "dimension": 3, "space": "left-posterior-superior",
                      "space directions": np.diag(spacing), "space origin": origin, "kinds": ["domain"] * 3,
                      "encoding": "gzip" if compression else "raw", "endian": "little",
                      "space units": ["mm", "mm", "mm"]}
            if provenance is not None:
                header["content"] = _provenance_summary(provenance)
                header[PROVENANCE_KEY] = _nrrd_escape(_provenance_json(provenance))
            lib.write(tmp, volume, header, index_order="C")
        elif kind == "nifti":
            affine = np.diag([-spacing[0], -spacing[1], spacing[2], 1.0])  # LPS -> RAS, as ITK writes NIfTI
            affine[:3, 3] = [-origin[0], -origin[1], origin[2]]
            image = lib.Nifti1Image(volume.transpose(2, 1, 0), affine)
            image.header.set_xyzt_units("mm")
            image.set_qform(affine, code=1)
            image.set_sform(affine, code=1)
            if provenance is not None:
                image.header["descrip"] = _provenance_summary(provenance)[:79].encode("ascii")
                image.header.extensions.append(
                    lib.nifti1.Nifti1Extension(_NIFTI_COMMENT, _provenance_json(provenance).encode("ascii")))
            lib.save(image, tmp)
        else:
            lib.WriteImage(_sitk_image(lib, volume, spacing, origin, provenance), tmp, bool(compression))
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _sitk_image(sitk, volume, spacing, origin, provenance=None):
    image = sitk.GetImageFromArray(volume)  # (nz, ny, nx) -> an image of size (nx, ny, nz)
    image.SetSpacing(tuple(float(s) for s in spacing))
    image.SetOrigin(tuple(float(o) for o in origin))
    image.SetDirection((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
    if provenance is not None:  # written by ITK's MetaImage writer as an extra header field
        image.SetMetaData(PROVENANCE_KEY, _provenance_json(provenance, _META_FIELD_LIMIT))
    return image


def _write_mhd(path, sitk, volume, spacing, origin, compression, provenance=None) -> None:
    """Header and data file written in a hidden folder beside ``path`` (so the header names the
    final data file), then moved: the data file first, the header last."""
    folder = os.path.dirname(os.path.abspath(path))
    remove_stale_temporaries(path)
    work = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.cbct-tmp-{os.getpid()}-", dir=folder)
    try:
        target = os.path.join(work, os.path.basename(path))
        sitk.WriteImage(_sitk_image(sitk, volume, spacing, origin, provenance), target, bool(compression))
        names = sorted(os.listdir(work), key=lambda n: n == os.path.basename(path))  # header last
        for name in names:
            os.replace(os.path.join(work, name), os.path.join(folder, name))
    finally:
        shutil.rmtree(work, ignore_errors=True)


# -- reading --------------------------------------------------------------------------------------

def _axis_aligned(path, directions, origin, shape_zyx):
    """``(spacing xyz, origin, flips)`` from LPS direction columns scaled by spacing (3x3, column
    k = axis k, x fastest); refuses rotations and permutations."""
    d = np.asarray(directions, dtype=np.float64)
    spacing = np.linalg.norm(d, axis=0)
    if not np.all(np.isfinite(d)) or np.any(spacing <= 0):
        raise ValueError(f"{path}: voxel axes {d.T.tolist()} are not finite non-zero vectors")
    unit = d / spacing
    off = unit - np.diag(np.diag(unit))
    if np.abs(off).max() > 1e-6 or np.any(np.abs(np.abs(np.diag(unit)) - 1) > 1e-6):
        raise ValueError(f"{path}: direction {np.round(unit, 6).tolist()} is not axis-aligned with x, y, z (LPS); "
                         "cbct volume grids have no rotation: resample it to an identity direction first")
    flips = np.diag(unit) < 0
    n_xyz = np.array(shape_zyx[::-1])
    origin = np.asarray(origin, dtype=np.float64) - np.where(flips, (n_xyz - 1) * spacing, 0.0)
    return spacing, origin, flips


def _apply_flips(volume, flips):
    axes = tuple(2 - k for k in range(3) if flips[k])  # x flip = array axis 2
    return np.ascontiguousarray(np.flip(volume, axis=axes) if axes else volume)


def read_itk_volume(path):
    """Read a MetaImage/NRRD/NIfTI volume: ``(float32 (nz, ny, nx), VolumeGrid)`` in our (LPS)
    frame.  ``ValueError`` naming the file for a damaged file, a header whose size disagrees with
    its data, a volume that is not 3-D scalar, or an oblique/permuted direction."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: file does not exist" if not os.path.exists(path) else f"{path}: is not a regular file")
    kind = _kind(path)
    lib = _library(path, kind)
    with _library_errors(path):
        if kind == "nrrd":
            header = lib.read_header(path)
            if int(header.get("dimension", 0)) != 3:
                raise ValueError(f"{path}: NRRD of dimension {header.get('dimension')}, expected a 3-D scalar volume")
            data, header = lib.read(path, index_order="C")
            space = str(header.get("space", "left-posterior-superior")).lower()
            directions = np.asarray(header.get("space directions", np.eye(3)), dtype=np.float64).T  # columns = axes
            origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64)
            if space in ("right-anterior-superior", "ras"):
                directions[:2] *= -1
                origin[:2] *= -1
            elif space not in ("left-posterior-superior", "lps"):
                raise ValueError(f"{path}: NRRD space {space!r}, expected left-posterior-superior or "
                                 "right-anterior-superior")
        elif kind == "nifti":
            image = lib.load(path)
            if len(image.shape) != 3:
                raise ValueError(f"{path}: NIfTI of shape {image.shape}, expected a 3-D scalar volume")
            data = np.asarray(image.dataobj, dtype=np.float32).transpose(2, 1, 0)  # (x, y, z) -> (z, y, x)
            affine = np.asarray(image.affine, dtype=np.float64)
            flip = np.diag([-1.0, -1.0, 1.0])  # RAS -> LPS
            directions = flip @ affine[:3, :3]
            origin = flip @ affine[:3, 3]
        else:
            reader = lib.ImageFileReader()
            reader.SetFileName(path)
            reader.ReadImageInformation()
            if reader.GetDimension() != 3 or reader.GetNumberOfComponents() != 1:
                raise ValueError(f"{path}: image of dimension {reader.GetDimension()} with {reader.GetNumberOfComponents()} "
                                 "components, expected a 3-D scalar volume")
            image = reader.Execute()
            data = lib.GetArrayFromImage(image)
            directions = np.asarray(image.GetDirection(), dtype=np.float64).reshape(3, 3) * np.asarray(image.GetSpacing())
            origin = np.asarray(image.GetOrigin(), dtype=np.float64)
    data = np.asarray(data)
    if data.ndim != 3 or data.dtype.kind not in "fiu":
        raise ValueError(f"{path}: data of shape {data.shape} and type {data.dtype}, expected a 3-D numeric volume")
    spacing, origin, flips = _axis_aligned(path, directions, origin, data.shape)
    volume = _apply_flips(data.astype(np.float32, copy=False), flips)
    try:
        grid = VolumeGrid(volume.shape, tuple(spacing), tuple(origin))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return volume, grid


def itk_volume_shape(path) -> tuple[int, int, int]:
    """``(nz, ny, nx)`` from the header only."""
    path = os.fspath(path)
    kind = _kind(path)
    lib = _library(path, kind)
    with _library_errors(path):
        if kind == "nrrd":
            sizes = [int(s) for s in lib.read_header(path)["sizes"]]
        elif kind == "nifti":
            sizes = [int(s) for s in lib.load(path).shape]
        else:
            reader = lib.ImageFileReader()
            reader.SetFileName(path)
            reader.ReadImageInformation()
            sizes = list(reader.GetSize())
    if len(sizes) != 3:
        raise ValueError(f"{path}: image of {len(sizes)} dimensions, expected a 3-D volume")
    return tuple(sizes[::-1])
