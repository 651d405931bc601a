"""The back-projector configuration file of the dissertation's appendix.

One ``key: value`` per line, with the appendix's keys::

    input file volume: projections.raw      # the projections to back-project (raw float32 LE)
    input file angles: raw_AngleN.txt       # one view angle per line, degrees
    output file: result.vol                 # raw float32 LE, (volume size)^3
    number of projections: 364
    voxel size (isotropic): 0.5             # mm
    isocenter: -127.75                      # mm, see below
    detector element size x (mm): 0.388
    detector element size y (mm): 0.776
    number of detectors x: 1014             # columns (u)
    number of detectors y: 374              # rows (v)
    source to isocenter: 647.7              # mm
    isocenter to detector: 520.7            # mm
    volume size: 512                        # voxels per axis

Interpretation (this module's reading of the dissertation's appendix): ``isocenter`` is the world coordinate of the centre of voxel
``[0, 0, 0]`` on every axis (``-(512-1)/2 * 0.5 = -127.75`` is a grid centred on the isocentre);
the angles put the source at ``SID (cos b, sin b, 0)`` (:func:`cbct.circular_geometry` with
``SDD = source to isocenter + isocenter to detector``); projections are raw float32
little-endian ``(number of projections, detectors y, detectors x)``.

Extensions, all optional:

* ``input file angles:`` may name a DXchange HDF5 file (usually the projections file itself): the
  angles are then its ``/exchange/theta`` (degrees).  With angles from another file, a DXchange
  projections file's ``theta`` must agree with them (the same count, each within 0.01 degree,
  :func:`cbct.scanner_files.check_dxchange_theta`), or the config is refused.
* ``input file geometry: FILE`` -- per-view poses, one view per line with 12 numbers
  ``sx sy sz dx dy dz ux uy uz vx vy vz`` in mm (:func:`cbct.io.read_poses`), or an imaging
  plan ``FILE.json`` written by ``cbct plan`` (its views in visiting order, with the config's
  detector element sizes, which are then required: :func:`cbct.planfile.plan_geometry`), replacing
  ``input file angles``.  The poses then define the geometry, so ``source to isocenter``,
  ``isocenter to detector`` and the detector element sizes become optional; where given they
  are checked against the poses (pixel sizes to 1e-6, distances to 1 % of the median view).
* ``geometry format:`` what ``input file geometry`` holds: ``poses`` (default), ``rtk`` (an RTK
  ``ThreeDCircularProjectionGeometry`` XML file, the default for ``.xml``; the projection images
  are taken as centred on the detector, their spacing the detector element sizes, which are then
  required), ``projection matrices`` (3x4 per view in pixel indices, :mod:`cbct.interop`) or
  ``plan`` (an imaging plan from ``cbct plan``, the default for ``.json``).
* ``filter:`` ``ram-lak`` (default), ``shepp-logan``, ``cosine``, ``hamming`` or ``hann``.
* ``device:`` ``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (default: CUDA if present).
* ``algorithm:`` ``fdk`` (default), ``sirt``, ``cgls`` or ``fista-tv`` (:mod:`cbct.iterative`, on a matched
  projector pair: for few or irregular views), with ``iterations:`` (default 100 for SIRT, 20 for
  CGLS), ``projector:`` ``siddon`` (default: the voxel-constant volume's exact intersection
  lengths) or ``joseph`` (the trilinear interpolant, 2 samples per voxel along each ray's
  dominant axis), for SIRT and FISTA-TV ``nonnegative:`` ``yes`` (default) or ``no``, for SIRT
  ``subsets:`` (ordered subsets of the views, default 1; at most the number of projections),
  and for FISTA-TV ``tv weight:`` (required, > 0; :func:`cbct.iterative.fista_tv`).  ``filter:``
  is FDK's only.
* scanner data (:mod:`cbct.preprocess`, :mod:`cbct.scanner_files`): ``input file volume`` may be
  a folder of per-view TIFF/PNG images or a glob (``views/proj_*.tif``, natural order), a BigTIFF
  stack or a DXchange HDF5 file (``/exchange/data``, with its ``data_white``/``data_dark``);
  ``input file flat:`` and ``input file dark:`` (images or stacks of frames) or ``air region:
  r0 r1 c0 c1`` make the projections detector counts, converted to ``-log((I - dark) /
  (flat - dark))``; ``flat and dark fields:`` ``mean`` (default: average the frames) or ``per
  view``; ``bad pixel mask: FILE`` (non-zero = bad, interpolated); ``detector crop: r0 r1 c0 c1``
  and ``detector binning: b`` (or ``bv bu``) update the geometry.  The detector keys describe
  the raw images.
* the output format follows the output file's extension: ``.raw``/``.vol`` (raw float32 LE),
  ``.h5``/``.hdf5`` (HDF5 with grid metadata), ``.tif``/``.tiff`` (multi-page float32).

Keys match case-insensitively with runs of spaces collapsed; anything else (unknown or
misspelled keys, duplicates, a line without ``:``) is an error that suggests the closest valid
key.  ``#`` starts a comment line.  Relative file names are relative to the folder holding the
config file.  Every error is a one-line ``ValueError`` naming the file, line and key.
"""

from __future__ import annotations

import difflib
import math
import os
from dataclasses import dataclass, field

import numpy as np

from .geometry import Geometry, VolumeGrid, circular_geometry
from .planfile import is_plan_file, plan_geometry

__all__ = [
    "BackprojectorConfig",
    "load_config",
    "parse_config",
    "check_backproject_files",
    "check_output_path",
    "geometry_difference",
    "APPENDIX_KEYS",
    "OPTIONAL_KEYS",
    "FILTERS",
]

# appendix key -> (field name, kind)
APPENDIX_KEYS = {
    "input file volume": ("projections_path", "path"),
    "input file angles": ("angles_path", "path"),
    "output file": ("output_path", "path"),
    "number of projections": ("n_projections", "count"),
    "voxel size (isotropic)": ("voxel_size_mm", "positive"),
    "isocenter": ("isocentre_mm", "number"),
    "detector element size x (mm)": ("pixel_size_x_mm", "positive"),
    "detector element size y (mm)": ("pixel_size_y_mm", "positive"),
    "number of detectors x": ("n_detectors_x", "count"),
    "number of detectors y": ("n_detectors_y", "count"),
    "source to isocenter": ("source_to_isocentre_mm", "positive"),
    "isocenter to detector": ("isocentre_to_detector_mm", "positive"),
    "volume size": ("volume_size", "count"),
}
# (a table like APPENDIX_KEYS, key -> (field, kind): data alike in shape, not code written twice)
OPTIONAL_KEYS = {
    "input file geometry": ("geometry_path", "path"),
    "filter": ("filter", "filter"),
    "device": ("device", "device"),
    "algorithm": ("algorithm", "algorithm"),
    "iterations": ("iterations", "count"),
    "nonnegative": ("nonnegative", "yes-no"),
    "projector": ("projector", "projector"),
    "subsets": ("subsets", "count"),
    "tv weight": ("tv_weight", "positive"),
    # detector counts in, line integrals out (cbct.preprocess)
    "input file flat": ("flat_path", "path"),
    "input file dark": ("dark_path", "path"),
    "flat and dark fields": ("field_mode", "field-mode"),
    "air region": ("air_region", "window"),
    "bad pixel mask": ("bad_pixel_path", "path"),
    "detector crop": ("crop", "window"),
    "detector binning": ("binning", "binning"),
    # what 'input file geometry' holds (cbct.interop): poses (default), rtk (default for .xml), projection matrices,
    # plan (a `cbct plan` file, default for .json)
    "geometry format": ("geometry_format", "geometry-format"),
}
ALL_KEYS = {**APPENDIX_KEYS, **OPTIONAL_KEYS}
# keys a pose file makes optional (the poses carry them)
POSE_IMPLIED_KEYS = (
    "input file angles",
    "detector element size x (mm)",
    "detector element size y (mm)",
    "source to isocenter",
    "isocenter to detector",
)
FILTERS = ("ram-lak", "shepp-logan", "cosine", "hamming", "hann")
ALGORITHMS = ("fdk", "sirt", "cgls", "fista-tv")
PROJECTORS = ("siddon", "joseph")  # cbct.operator.MATCHED_METHODS (not imported: the config loads without Warp)
#: iterations when the config does not say
DEFAULT_ITERATIONS = {"sirt": 100, "cgls": 20, "fista-tv": 50}


def _norm_key(key: str) -> str:
    # the keys keep the dissertation's spelling "isocenter"; "isocentre", the package's, is accepted too
    return " ".join(key.strip().lower().split()).replace("isocentre", "isocenter")


@dataclass(frozen=True)
class BackprojectorConfig:
    """A parsed and checked back-projector configuration.

    Paths are absolute (resolved against the config file's folder).  ``geometry`` is ``None``
    when the config was loaded with ``geometry=False``.  Distances are mm.
    """

    path: str | None
    text: str
    projections_path: str
    output_path: str
    n_projections: int
    detector_shape: tuple[int, int]  # (number of detectors y, number of detectors x) = (nv, nu)
    grid: VolumeGrid
    geometry: Geometry | None
    angles_path: str | None = None
    geometry_path: str | None = None
    angles_deg: np.ndarray | None = None
    pixel_size_mm: tuple[float, float] | None = None  # (x, y), None only in pose mode when not given
    source_to_isocentre_mm: float | None = None
    isocentre_to_detector_mm: float | None = None
    filter: str = "ram-lak"
    device: str | None = None
    algorithm: str = "fdk"
    iterations: int | None = None  # SIRT / CGLS only (None: fdk)
    nonnegative: bool = True  # SIRT only
    projector: str = "siddon"  # SIRT / CGLS only
    subsets: int = 1  # SIRT only
    tv_weight: float | None = None  # FISTA-TV only
    # preprocessing of detector counts (cbct.preprocess); the geometry above is the raw detector's
    flat_path: str | None = None
    dark_path: str | None = None
    field_mode: str = "mean"
    air_region: tuple | None = None
    bad_pixel_path: str | None = None
    crop: tuple | None = None
    binning: tuple | None = None
    lines: dict = field(default_factory=dict)  # appendix/optional key -> line number

    @property
    def input_paths(self) -> list[str]:
        """Every file the back projector reads (config, projections, angles or poses)."""
        return [p for p in (self.path, self.projections_path, self.angles_path, self.geometry_path, self.flat_path,
                            self.dark_path, self.bad_pixel_path) if p]

    @property
    def counts_input(self) -> bool:
        """True when the projections are detector counts (a flat field or an air region is given)."""
        return self.flat_path is not None or self.air_region is not None

    def where(self, key: str) -> str:
        """``'FILE line N: 'key''`` for messages about one key."""
        line = self.lines.get(key)
        src = self.path or "<config>"
        return f"{src} line {line}: {key!r}" if line else f"{src}: {key!r}"

    @property
    def notes(self) -> list[str]:
        """Remarks on a config that is valid but probably not what was meant: an angles file
        whose angles all lie within 2*pi *degrees* (likely written in radians)."""
        notes = []
        a = self.angles_deg
        if a is not None and len(a) >= 3 and np.ptp(a) > 0 and np.abs(a).max() <= 2 * math.pi + 1e-6:
            notes.append(
                f"{self.where('input file angles')}: the angles span only {np.ptp(a):.4g} deg; the file is read in "
                "degrees (if it holds radians, multiply by 180/pi)"
            )
        return notes

    def summary(self) -> str:
        """One line: the geometry and grid as understood, the filter and the output file."""
        if self.algorithm == "fdk":
            method = f"filter {self.filter}"
        else:
            method = f"{self.algorithm.upper()}, {self.iterations} iterations" + (
                ", x >= 0" if self.algorithm != "cgls" and self.nonnegative else "") + (
                f", {self.subsets} subsets" if self.subsets > 1 else "") + (
                f", TV weight {self.tv_weight:g}" if self.tv_weight is not None else "") + (
                f", {self.projector} projector" if self.projector != "siddon" else "")
        return f"{self.geometry_summary()}; {method}; output {os.path.basename(self.output_path)}"

    def geometry_summary(self) -> str:
        """One line describing the views, detector and volume grid as understood."""
        g, grid = self.geometry, self.grid
        nv, nu = self.detector_shape
        if self.geometry_path:
            views = f"{self.n_projections} views from poses {os.path.basename(self.geometry_path)}"
            if g is not None:
                sid = g.source_to_isocentre_mm
                sdd = g.source_to_detector_mm
                views += f" (source-isocentre {sid.min():.6g}..{sid.max():.6g} mm, source-detector {sdd.min():.6g}..{sdd.max():.6g} mm)"
        else:
            a = self.angles_deg
            views = (
                f"{self.n_projections} views on a circle, angles {a.min():.6g}..{a.max():.6g} deg, "
                f"source-isocentre {self.source_to_isocentre_mm:g} mm, isocentre-detector {self.isocentre_to_detector_mm:g} mm"
            )
        if self.pixel_size_mm is not None:
            pixels = f"detector {nu} x {nv} of {self.pixel_size_mm[0]:g} x {self.pixel_size_mm[1]:g} mm"
        else:
            pixels = f"detector {nu} x {nv}"
        n = grid.nx
        return (
            f"{views}; {pixels} (x by y); volume {n}^3 of {grid.voxel_size_mm[0]:g} mm, voxel [0,0,0] at "
            f"{grid.origin_mm[0]:g} mm"
        )


def _suggest(key: str, options) -> str:
    close = difflib.get_close_matches(key, list(options), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def parse_config(text: str, source: str = "<config>") -> tuple[dict, dict]:
    """Split config text into ``({key: value string}, {key: line number})`` with key checks.

    Raises ``ValueError`` for lines without ``:``, unknown keys (with the closest valid key),
    duplicate keys and empty values.
    """
    values: dict[str, str] = {}
    lines: dict[str, int] = {}
    text = text[1:] if text.startswith("\ufeff") else text  # a byte-order mark is not part of the first key
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if ":" not in line:
            raise ValueError(f"{source} line {number}: expected 'key: value', got {line!r}{_suggest(_norm_key(line), ALL_KEYS)}")
        key_text, value = line.split(":", 1)
        key = _norm_key(key_text)
        value = value.strip()
        if key not in ALL_KEYS:
            raise ValueError(f"{source} line {number}: unknown key {key_text.strip()!r}{_suggest(key, ALL_KEYS)}")
        if key in values:
            raise ValueError(f"{source} line {number}: {key!r} given twice (first on line {lines[key]})")
        if not value:
            raise ValueError(f"{source} line {number}: {key!r} has no value")
        values[key] = value
        lines[key] = number
    return values, lines


def _convert(kind: str, value: str, where: str):
    if kind == "path":
        return value
    if kind == "count":
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"{where}: expected a positive integer, got {value!r}") from None
        if not (math.isfinite(number) and number == int(number) and number >= 1):
            raise ValueError(f"{where}: expected a positive integer, got {value!r}")
        return int(number)
    if kind in ("positive", "number"):
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"{where}: expected a {'positive ' if kind == 'positive' else ''}number, got {value!r}") from None
        if not math.isfinite(number):
            raise ValueError(f"{where}: expected a finite number, got {value!r}")
        if kind == "positive" and not number > 0:
            raise ValueError(f"{where}: expected a positive number, got {value!r}")
        return number
    if kind == "filter":
        name = value.lower().replace("_", "-").replace(" ", "-")
        # common spellings of the same windows
        name = {"ramlak": "ram-lak", "ramp": "ram-lak", "shepplogan": "shepp-logan", "hanning": "hann"}.get(
            name.replace("-", ""), name
        )
        if name not in FILTERS:
            raise ValueError(f"{where}: unknown filter {value!r}, expected one of {', '.join(FILTERS)}{_suggest(name, FILTERS)}")
        return name
    if kind in ("algorithm", "projector"):
        options = ALGORITHMS if kind == "algorithm" else PROJECTORS
        name = value.strip().lower()
        if name not in options:
            raise ValueError(f"{where}: unknown {kind} {value!r}, expected one of {', '.join(options)}"
                             f"{_suggest(name, options)}")
        return name
    if kind == "yes-no":
        name = value.strip().lower()
        if name in ("yes", "true", "on", "1"):
            return True
        if name in ("no", "false", "off", "0"):
            return False
        raise ValueError(f"{where}: expected yes or no, got {value!r}")
    if kind == "geometry-format":
        name = " ".join(value.lower().replace("-", " ").split())
        options = ("poses", "rtk", "projection matrices", "plan")
        if name not in options:
            raise ValueError(f"{where}: expected one of {', '.join(options)}, got {value!r}{_suggest(name, options)}")
        return name
    if kind == "field-mode":
        name = " ".join(value.lower().replace("-", " ").split())
        if name not in ("mean", "per view"):
            raise ValueError(f"{where}: expected 'mean' (average the frames) or 'per view' (one frame per view), got {value!r}")
        return name
    if kind in ("window", "binning"):
        parts = value.replace(",", " ").split()
        want = (4,) if kind == "window" else (1, 2)
        try:
            numbers = [float(x) for x in parts]
        except ValueError:
            numbers = []
        if len(numbers) not in want or not all(math.isfinite(x) and x == int(x) and x >= (0 if kind == "window" else 1)
                                               for x in numbers):
            expected = ("4 integers 'row_start row_stop col_start col_stop' (pixels, half-open)" if kind == "window"
                        else "a positive integer, or 'rows columns'")
            raise ValueError(f"{where}: expected {expected}, got {value!r}")
        return tuple(int(x) for x in numbers)
    if kind == "device":
        name = value.lower()
        if name in ("auto", "cpu", "cuda") or (name.startswith("cuda:") and name[5:].isdigit()):
            return None if name == "auto" else name
        raise ValueError(f"{where}: expected cpu, cuda, cuda:N or auto, got {value!r}")
    raise AssertionError(kind)


def _resolve(base: str, value: str) -> str:
    value = os.path.expanduser(value)
    return os.path.abspath(value if os.path.isabs(value) else os.path.join(base, value))


def load_config(path=None, *, text: str | None = None, geometry: bool = True, base_dir: str | None = None) -> BackprojectorConfig:
    """Read and check a back-projector config file (the appendix format plus extensions).

    Parameters
    ----------
    path : the config file (or None with ``text``).
    text : config text to parse instead of reading ``path``.
    geometry : also read the angles or pose file and build the :class:`~cbct.Geometry`
        (``False``: only the keys are checked; ``geometry`` is None).
    base_dir : folder relative file names refer to (default: the config file's folder, or the
        current folder for ``text``).

    Every problem is a one-line ``ValueError`` naming the file, line and key: missing
    required keys, unknown/misspelled keys (with a suggestion), values that are not (positive)
    numbers or integers, missing angles/pose files, a wrong number of angles or poses,
    malformed or degenerate poses.  Projection and output files are checked separately by
    :func:`check_backproject_files` (they depend on the command).
    """
    from . import io

    if text is None:
        if path is None:
            raise ValueError("load_config: give a config file path or text")
        path = os.path.abspath(os.fspath(path))
        if not os.path.isfile(path):
            raise ValueError(f"{path}: config file does not exist" if not os.path.exists(path) else f"{path}: is not a file")
        try:
            with open(path, encoding="utf-8-sig") as f:  # a byte-order mark is not part of the first key
                text = f.read()
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not a text file (expected 'key: value' lines)") from None
    source = path or "<config>"
    if base_dir is None:
        base_dir = os.path.dirname(path) if path else os.getcwd()
    raw, lines = parse_config(text, source)

    pose_mode = "input file geometry" in raw
    if pose_mode and "input file angles" in raw:
        raise ValueError(
            f"{source} line {lines['input file angles']}: give either 'input file angles' or 'input file geometry' "
            f"(line {lines['input file geometry']}), not both"
        )
    required = [k for k in APPENDIX_KEYS if not (pose_mode and k in POSE_IMPLIED_KEYS)]
    missing = [k for k in required if k not in raw]
    if missing:
        more = f" (and {len(missing) - 1} more: {', '.join(repr(k) for k in missing[1:])})" if len(missing) > 1 else ""
        raise ValueError(f"{source}: missing required key {missing[0]!r}{more}")

    values = {}
    for key, value in raw.items():
        fieldname, kind = ALL_KEYS[key]
        where = f"{source} line {lines[key]}: {key!r}"
        values[fieldname] = _convert(kind, value, where)
        if kind == "path":
            values[fieldname] = _resolve(base_dir, values[fieldname])

    def where(key):
        return f"{source} line {lines[key]}: {key!r}"

    algorithm = values.get("algorithm", "fdk")
    if algorithm == "fdk":
        for key in ("iterations", "nonnegative", "projector", "subsets", "tv weight"):
            if key in raw:
                raise ValueError(f"{where(key)}: only for the iterative algorithms (sirt, cgls, fista-tv; this config "
                                 "reconstructs by FDK)")
    else:
        if "filter" in raw:
            raise ValueError(f"{where('filter')}: only for 'algorithm: fdk' ({algorithm} does not filter)")
        if algorithm == "cgls" and "nonnegative" in raw:
            raise ValueError(f"{where('nonnegative')}: only for 'algorithm: sirt' (CGLS has no constraints)")
        if algorithm != "sirt" and "subsets" in raw:
            raise ValueError(f"{where('subsets')}: only for 'algorithm: sirt' ({algorithm.upper()} uses every view at "
                             "each step)")
        if algorithm != "fista-tv" and "tv weight" in raw:
            raise ValueError(f"{where('tv weight')}: only for 'algorithm: fista-tv'")
        if algorithm == "fista-tv" and "tv weight" not in raw:
            raise ValueError(f"{where('algorithm')}: 'algorithm: fista-tv' needs a 'tv weight:' line (the TV term's "
                             "weight, > 0; see cbct.fista_tv)")
    iterations = values.get("iterations", DEFAULT_ITERATIONS.get(algorithm))
    if "input file flat" in raw and "air region" in raw:
        raise ValueError(f"{where('air region')}: give either 'input file flat' (line {lines['input file flat']}) or "
                         "'air region' for the open-beam intensity, not both")
    for key in ("input file dark", "flat and dark fields", "bad pixel mask"):
        if key in raw and "input file flat" not in raw and "air region" not in raw:
            raise ValueError(f"{where(key)}: only for detector counts: give 'input file flat' or 'air region' too")
    if "flat and dark fields" in raw and "input file flat" not in raw and "input file dark" not in raw:
        raise ValueError(f"{where('flat and dark fields')}: no flat or dark file to average")

    n_views = values["n_projections"]
    if values.get("subsets", 1) > n_views:
        raise ValueError(f"{where('subsets')}: expected at most the number of projections ({n_views}), "
                         f"got {values['subsets']}")
    nv, nu = values["n_detectors_y"], values["n_detectors_x"]
    size = values["volume_size"]
    try:
        grid = VolumeGrid((size, size, size), values["voxel_size_mm"], (values["isocentre_mm"],) * 3)
    except ValueError as exc:  # name the config line the value came from
        message = str(exc)
        key = {"grid shape": "volume size", "voxel_size_mm": "voxel size (isotropic)", "origin_mm": "isocenter"}.get(
            message.split(":", 1)[0])
        raise ValueError(f"{where(key)}: {message.split(':', 1)[1].strip()}" if key else message) from None
    pixel = None
    if "pixel_size_x_mm" in values and "pixel_size_y_mm" in values:
        pixel = (values["pixel_size_x_mm"], values["pixel_size_y_mm"])
    elif pose_mode and ("pixel_size_x_mm" in values) != ("pixel_size_y_mm" in values):
        given = "detector element size x (mm)" if "pixel_size_x_mm" in values else "detector element size y (mm)"
        other = "detector element size y (mm)" if given.endswith("x (mm)") else "detector element size x (mm)"
        raise ValueError(f"{where(given)}: given without {other!r} (give both or neither with a pose file)")
    sid = values.get("source_to_isocentre_mm")
    iso_det = values.get("isocentre_to_detector_mm")

    if "geometry format" in raw and not pose_mode:
        raise ValueError(f"{where('geometry format')}: only with 'input file geometry'")
    geometry_format = values.get("geometry_format")
    if geometry_format is None and pose_mode:
        geometry_format = ("rtk" if values["geometry_path"].lower().endswith(".xml") else
                           "plan" if is_plan_file(values["geometry_path"]) else "poses")
    angles = None
    geom = None
    if geometry:
        for key in ("input file angles", "input file geometry"):
            if key in raw:
                p = values[ALL_KEYS[key][0]]
                if not os.path.exists(p):
                    raise ValueError(f"{where(key)}: file {p} does not exist")
                if not os.path.isfile(p):
                    raise ValueError(f"{where(key)}: {p} is not a file")
        if pose_mode and geometry_format == "plan":
            # an imaging plan from `cbct plan`: poses without a pixel pitch, so the config gives it
            if pixel is None:
                raise ValueError(f"{where('input file geometry')}: a plan file needs 'detector element size x (mm)' "
                                 "and 'detector element size y (mm)' (its poses carry no pixel pitch)")
            geom = plan_geometry(values["geometry_path"], (nv, nu), pixel, expected_count=n_views)
            _check_pose_consistency(geom, pixel, sid, iso_det, where)
        elif pose_mode and geometry_format == "rtk":
            from .interop import read_rtk_geometry

            if pixel is None:
                raise ValueError(f"{where('input file geometry')}: an RTK geometry needs 'detector element size x (mm)' "
                                 "and 'detector element size y (mm)' (the projection images' spacing, not in the XML)")
            # the projection images' origin is taken as centred on the detector (RTK's default for TIFF stacks)
            geom = read_rtk_geometry(values["geometry_path"], (nv, nu), pixel, expected_count=n_views)
        elif pose_mode and geometry_format == "projection matrices":
            from .interop import read_projection_matrices

            sdd = sid + iso_det if sid is not None and iso_det is not None else None
            geom = read_projection_matrices(values["geometry_path"], (nv, nu), source_to_detector_mm=sdd,
                                            expected_count=n_views)
            if sdd is not None:
                _check_pose_consistency(geom, pixel, None, None, where)
        elif pose_mode:
            geom = io.read_poses(values["geometry_path"], (nv, nu), expected_count=n_views)
            _check_pose_consistency(geom, pixel, sid, iso_det, where)
        else:
            from .scanner_files import is_dxchange, read_dxchange_theta

            if is_dxchange(values["angles_path"]):  # a DXchange file: its /exchange/theta (degrees)
                angles = read_dxchange_theta(values["angles_path"], expected_count=n_views)
            else:
                angles = io.read_angles(values["angles_path"], expected_count=n_views)
            geom = circular_geometry(np.deg2rad(angles), sid, sid + iso_det, pixel, (nv, nu))

    return BackprojectorConfig(
        path=path,
        text=text,
        projections_path=values["projections_path"],
        output_path=values["output_path"],
        n_projections=n_views,
        detector_shape=(nv, nu),
        grid=grid,
        geometry=geom,
        angles_path=values.get("angles_path"),
        geometry_path=values.get("geometry_path"),
        angles_deg=angles,
        pixel_size_mm=pixel,
        source_to_isocentre_mm=sid,
        isocentre_to_detector_mm=iso_det,
        filter=values.get("filter", "ram-lak"),
        device=values.get("device"),
        algorithm=algorithm,
        iterations=iterations,
        nonnegative=values.get("nonnegative", True),
        projector=values.get("projector", "siddon"),
        subsets=values.get("subsets", 1),
        tv_weight=values.get("tv_weight"),
        flat_path=values.get("flat_path"),
        dark_path=values.get("dark_path"),
        field_mode=values.get("field_mode", "mean"),
        air_region=values.get("air_region"),
        bad_pixel_path=values.get("bad_pixel_path"),
        crop=values.get("crop"),
        binning=values.get("binning"),
        lines=dict(lines),
    )


def _check_pose_consistency(geom: Geometry, pixel, sid, iso_det, where) -> None:
    pitch = geom.pixel_pitch_mm
    if pixel is not None:
        for axis, key in ((0, "detector element size x (mm)"), (1, "detector element size y (mm)")):
            k = int(np.argmax(np.abs(pitch[:, axis] - pixel[axis])))
            if abs(pitch[k, axis] - pixel[axis]) > 1e-6 * pixel[axis]:
                raise ValueError(
                    f"{where(key)}: {pixel[axis]:g} mm disagrees with the pose file "
                    f"(|{'uv'[axis]}| = {pitch[k, axis]:.9g} mm in view {k})"
                )
    sid_views = geom.source_to_isocentre_mm
    if sid is not None and abs(np.median(sid_views) - sid) > 0.01 * sid:
        raise ValueError(f"{where('source to isocenter')}: {sid:g} mm disagrees with the pose file (median {np.median(sid_views):.6g} mm)")
    if iso_det is not None:
        iso_det_views = geom.source_to_detector_mm - sid_views
        if abs(np.median(iso_det_views) - iso_det) > 0.01 * iso_det:
            raise ValueError(
                f"{where('isocenter to detector')}: {iso_det:g} mm disagrees with the pose file (median {np.median(iso_det_views):.6g} mm)"
            )


def _same_file(a: str, b: str) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_output_path(output: str, inputs, what: str) -> None:
    """Raise ``ValueError`` unless ``output`` can be written: its folder exists, it is not a
    folder, its extension is a known format, and it is none of the ``inputs`` (paths); for a
    raw output the same holds for its sidecar ``<output>.json``, written with it."""
    from .io import file_format, sidecar_path

    folder = os.path.dirname(os.path.abspath(output))
    if not os.path.isdir(folder):
        raise ValueError(f"{what}: output folder {folder} does not exist")
    if os.path.isdir(output):
        raise ValueError(f"{what}: {output} is a folder, expected a file name")
    written = [(output, "")]
    if file_format(output, what) == "raw":
        side = sidecar_path(output)
        if os.path.isdir(side):
            raise ValueError(f"{what}: the sidecar {side} of the raw output is a folder; remove it or choose "
                             "a different output file")
        written.append((side, f"the sidecar {side} of "))
    for p in inputs:
        for target, whose in written:
            if p and _same_file(target, p):
                raise ValueError(f"{what}: {whose}{output} is also an input file; choose a different output file")


def check_backproject_files(config: BackprojectorConfig) -> list[str]:
    """Check the files of a back-projection before anything is read or written.

    The projections file must exist and hold ``number of projections x detectors y x
    detectors x`` float32 samples (raw: size from ``os.stat``; HDF5/TIFF: stored shape);
    the output folder must exist and the output must not be an input file.  Returns notes
    for the user (e.g. an HDF5/TIFF projections file that stores a different geometry).
    """
    from . import io
    from .scanner_files import is_bigtiff, is_dxchange, is_image_series, scan_shape

    notes: list[str] = []
    key = "input file volume"
    p = config.projections_path
    nv, nu = config.detector_shape
    shape = (config.n_projections, nv, nu)
    if is_image_series(p) or is_dxchange(p) or (p.lower().endswith((".tif", ".tiff")) and is_bigtiff(p)):
        try:
            stored = scan_shape(p)
        except ValueError as exc:
            raise ValueError(f"{config.where(key)}: {exc}") from None
        if stored != shape:
            raise ValueError(f"{config.where(key)}: {os.path.basename(p.rstrip(os.sep)) or p} holds {stored[0]} images of "
                             f"{stored[1]} x {stored[2]} (rows x columns), expected {shape[0]} of {nv} x {nu} "
                             "(number of projections, detectors y, detectors x)")
        if is_dxchange(p) and config.angles_deg is not None and not _same_file(p, config.angles_path):
            from .scanner_files import check_dxchange_theta

            try:  # a circular geometry from an angles file: the file's own angles must agree
                check_dxchange_theta(p, config.angles_deg, config.angles_path)
            except ValueError as exc:
                raise ValueError(f"{config.where('input file angles')}: {exc}") from None
        check_output_path(config.output_path, config.input_paths, config.where("output file"))
        return notes
    if not os.path.exists(p):
        raise ValueError(f"{config.where(key)}: projections file {p} does not exist")
    if not os.path.isfile(p):
        raise ValueError(f"{config.where(key)}: {p} is not a file")
    fmt = io.file_format(p, config.where(key))
    if fmt == "raw":
        expected = config.n_projections * nv * nu * 4
        actual = os.stat(p).st_size
        if actual != expected:
            raise ValueError(
                f"{config.where(key)}: {os.path.basename(p)} has {actual} bytes, expected {expected} "
                f"(number of projections {config.n_projections} x detectors y {nv} x detectors x {nu} x 4-byte float32)"
            )
    else:
        stored = io.projections_file_shape(p)
        if stored != shape:
            raise ValueError(
                f"{config.where(key)}: {os.path.basename(p)} holds projections of shape {stored}, expected {shape} "
                "(number of projections, detectors y, detectors x)"
            )
        stored_geometry = io.projections_file_geometry(p)
        if stored_geometry is not None and config.geometry is not None:
            note = geometry_difference(stored_geometry, config.geometry)
            if note:
                notes.append(f"{os.path.basename(p)} stores {note}; reconstructing with the config's geometry")
    check_output_path(config.output_path, config.input_paths, config.where("output file"))
    return notes


def geometry_difference(stored: Geometry, described: Geometry, tolerance_mm: float = 1e-3) -> str | None:
    """None if two geometries agree to ``tolerance_mm`` in every vector, else a short description.

    Differing geometries are legitimate (projections simulated with actual robot poses,
    reconstructed with the nominal ones), so this is reported, not refused.
    """
    if stored.shape != described.shape or stored.n_views != described.n_views:
        return f"a geometry of {stored.n_views} views of {stored.shape}, not {described.n_views} views of {described.shape}"
    diff = np.abs(stored.to_cone_vec() - described.to_cone_vec()).max(axis=1)
    worst = int(np.argmax(diff))
    if diff[worst] <= tolerance_mm:
        return None
    return f"a geometry that differs from the config's by up to {diff[worst]:.4g} mm (view {worst})"
