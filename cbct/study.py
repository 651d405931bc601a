"""The positioning-error sensitivity study of the dissertation's chapter 5, reproduced and extended.

For each error case (Table 5-1, plus user-defined and robot-derived cases) and each seed:

1. perturb the nominal circular scan's poses (the *actual* geometry the projector sees),
2. project the phantom with the actual poses -- exact analytic line integrals by default
   (``projector="analytic"``), or voxel ray-marching (``projector="raymarch"``),
3. reconstruct by FDK with the *nominal* poses,
4. compare with the error-free reconstruction (the dissertation's gold standard ``f0``: case 1
   has RMSe 0 and r 1) and with the phantom itself: correlation r on the centre slice (eq. 5.2),
   RMS error (eq. 5.3 and the conventional one), relative error (%), line profiles, and the MTF
   (eq. 5.1) on the sine-wave phantom, normalised by the phantom's own MTF.

Cases that share a magnitude share the random draws (``robots.errors.draw_unit_errors``): the
seed-``s`` errors of case 3 are exactly twice those of case 2, and case 4 adds orientation
errors to case 2's position errors, so differences between cases are not sampling noise.

With ``noise_i0`` every case's projections also carry photon (transmission) noise, the same
noise for every case at a seed (:func:`study_noise`), and case 1 runs for every seed: against the
noise-free gold standard it measures the noise floor that a positioning error must rise above.

The default size keeps the dissertation's physical scale where it matters for the errors --
0.5 mm voxels, the 0.388 x 0.776 mm detector pitch, SID 647.7 mm, isocentre to detector
520.7 mm, 360 views -- on a smaller field of view (128^3 voxels = 64 mm, the detector cropped to
cover it), so a 2-core CPU finishes in minutes; ``full=True`` uses the dissertation's sizes
(512^3, 1014 x 374 detector, and 2048 ray-marching steps where ray-marching is used).

Everything is written under ``out/``: ``results.json``, ``results.csv``, ``report.md``, the
figures, and ``partial/`` (one file per finished case x seed, used by ``resume=True``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import platform
import sys
import time
import tomllib
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .geometry import Geometry, VolumeGrid, circular_geometry
from .device import seconds_since

__all__ = ["StudyCase", "StudyConfig", "default_cases", "load_config", "run_study", "study_noise", "noise_seed",
           "METRIC_NAMES"]

# The reference scan of the dissertation (chapter 5 Methods).
REFERENCE_SOURCE_TO_ISOCENTRE_MM = 647.7
REFERENCE_ISOCENTRE_TO_DETECTOR_MM = 520.7
REFERENCE_PIXEL_PITCH_MM = (0.388, 0.776)
REFERENCE_DETECTOR = (1014, 374)  # (nu, nv)
REFERENCE_SIZE = 512
REFERENCE_VIEWS = 360
# Smallest study volume: the metrics correlate the centre slice inside the field of view, and a
# grid of fewer than 8 voxels a side leaves too few (size 1: a single voxel, r undefined).
MIN_SIZE = 8
REFERENCE_RAY_STEPS = 2048

METRIC_NAMES = ("r", "rms_eq53", "rms", "relative_error_percent")

# the noise model's attenuation (1/mm) of phantom density 1 (the modified Shepp-Logan skull), as
# in `cbct phantom/project --density 0.02` ("0.02 for attenuation in 1/mm")
DEFAULT_NOISE_DENSITY = 0.02
# transmission_noise cannot draw expected counts beyond 1e18 (numpy's Poisson sampler)
MAX_NOISE_I0 = 1e18


@dataclass(frozen=True)
class StudyCase:
    """One error case.

    ``kind="uniform"``: Table 5-1 style independent uniform errors bounded by ``position_mm`` on
    each coordinate and ``orientation_rad`` on each angle, for source and detector, per view.
    ``source_lever_mm`` / ``detector_lever_mm`` (default 0: Table 5-1's model) put the centre the
    orientation error turns about that far behind the focal spot / the detector face on the
    central ray (the tube's mount, the arm's flange), so orientation errors also move them
    (``robots.errors.apply_uniform_errors``).
    ``kind="robot"``: robot-derived errors (``robots.errors.robot_derived_geometry``) with the
    options in ``robot`` (e.g. ``{"dh_residual_mm": 0.05, "encoder": True}``).
    """

    number: int
    name: str
    kind: str = "uniform"
    position_mm: float = 0.0
    orientation_rad: float = 0.0
    robot: dict = field(default_factory=dict)
    source_lever_mm: float = 0.0
    detector_lever_mm: float = 0.0

    def __post_init__(self):
        if self.kind not in ("uniform", "robot"):
            raise ValueError(f"case {self.number}: kind: expected 'uniform' or 'robot', got {self.kind!r}")
        for name in ("position_mm", "orientation_rad", "source_lever_mm", "detector_lever_mm"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"case {self.number}: {name}: expected a non-negative number, got {value!r}")
        if not isinstance(self.robot, dict):
            raise ValueError(f"case {self.number}: robot: expected a table of options, got {self.robot!r}")
        for key, value in self.robot.items():
            _check_robot_option(self.number, key, value)

    @property
    def error_free(self) -> bool:
        return self.kind == "uniform" and self.position_mm == 0 and self.orientation_rad == 0

    def describe(self) -> str:
        if self.kind == "robot":
            opts = ", ".join(f"{k}={v}" for k, v in sorted(self.robot.items()))
            return f"robot-derived errors ({opts})" if opts else "robot-derived errors"
        text = f"{self.position_mm * 1000:g} um, {math.degrees(self.orientation_rad):g} deg"
        levers = [f"{name} lever {mm:g} mm" for name, mm in (("source", self.source_lever_mm), ("detector", self.detector_lever_mm)) if mm]
        return text + (f" ({', '.join(levers)})" if levers else "")


# robots.errors.robot_derived_geometry options a case may set, and what each must be
_ROBOT_OPTIONS = {
    "encoder": "bool", "calibrated": "bool", "dh_residual_mm": "number", "dh_residual_deg": "number",
    "load_kg": "number", "source_load_kg": "number", "choose": ("first", "continuous"),
    "utr_encoder_step": "steps", "pa10_encoder_step": "steps",
}


def _check_robot_option(number, key, value) -> None:
    """Robot-derived error options are checked when the case is made, not deep in a run."""
    where = f"case {number}: robot option {key!r}"
    kind = _ROBOT_OPTIONS.get(key)
    if kind is None:
        raise ValueError(f"case {number}: unknown robot option {key!r} (expected one of {', '.join(sorted(_ROBOT_OPTIONS))})")
    if kind == "bool" and not isinstance(value, bool):
        raise ValueError(f"{where}: expected true or false, got {value!r}")
    if kind == "number" and (isinstance(value, bool) or not isinstance(value, (int, float))
                             or not math.isfinite(value) or value < 0):
        raise ValueError(f"{where}: expected a non-negative number, got {value!r}")
    if isinstance(kind, tuple) and value not in kind:
        raise ValueError(f"{where}: expected one of {', '.join(kind)}, got {value!r}")
    if kind == "steps" and value is not None and not (
            isinstance(value, (list, tuple)) and value
            and all(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in value)):
        raise ValueError(f"{where}: expected a list of positive step sizes, got {value!r}")


def _positive_int(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and value >= 1


def _positive_number(value) -> bool:
    return (not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
            and math.isfinite(value) and value > 0)


def default_cases() -> list[StudyCase]:
    """The six cases of Table 5-1."""
    from robots.errors import table_5_1_cases

    return [StudyCase(c.number, c.description, "uniform", c.position_mm, c.orientation_rad) for c in table_5_1_cases()]


@dataclass(frozen=True)
class StudyConfig:
    """Everything a study run depends on (sizes in voxels/pixels, lengths in mm).

    ``detector=None`` crops the reference pitch's detector to just cover the volume's field of
    view (plus ``detector_margin_px``).  ``cases`` lists case numbers to run from ``case_table``
    (default: Table 5-1).  Seeds are ``seed, seed + 1, ...``.

    ``noise_i0`` (photons per pixel without attenuation) adds transmission noise
    (:func:`cbct.noise.transmission_noise`, with ``noise_electronic_sigma`` counts of Gaussian
    detector noise) to every case's projections, case 1 included, before FDK; the gold standard
    stays noise-free.  The phantom's densities are in arbitrary units (the modified Shepp-Logan
    skull is 1), so the noise is drawn on the line integrals times ``noise_density``, the
    attenuation in 1/mm of density 1 (default 0.02, ``cbct project --density``'s example), and
    divided back.  See :func:`study_noise`.  ``None`` (default): no noise, as before.
    """

    size: int = 128
    voxel_size_mm: float = 0.5
    views: int = REFERENCE_VIEWS
    detector: tuple[int, int] | None = None  # (nu, nv)
    pixel_pitch_mm: tuple[float, float] = REFERENCE_PIXEL_PITCH_MM
    source_to_isocentre_mm: float = REFERENCE_SOURCE_TO_ISOCENTRE_MM
    isocentre_to_detector_mm: float = REFERENCE_ISOCENTRE_TO_DETECTOR_MM
    seeds: int = 3
    seed: int = 0
    cases: tuple[int, ...] | None = None
    case_table: tuple[StudyCase, ...] | None = None
    projector: str = "analytic"
    ray_steps: int | None = None
    filter: str = "ram-lak"
    cutoff: float = 1.0
    supersample: int = 3
    mtf: bool = True
    mtf_voxel_size_mm: float = 0.25
    mtf_frequencies: tuple[float, ...] | None = None
    mtf_half_band: int = 1
    phantom_volume: str | None = None  # a head volume file standing in for the gold-standard scan
    phantom_blur_mm: float = 0.0  # Gaussian sigma (mm) band-limiting the phantom like a scanner's PSF
    device: str | None = None
    detector_margin_px: int = 4
    trajectory: str = "circle"  # or "arc": a short scan over arc_deg (Parker-weighted)
    arc_deg: tuple[float, float] = (-190.0, 10.0)  # the arc the default robot placement reaches
    noise_i0: float | None = None  # photons per pixel without attenuation; None: noise-free projections
    noise_electronic_sigma: float = 0.0  # Gaussian detector noise, counts (only with noise_i0)
    noise_density: float = DEFAULT_NOISE_DENSITY  # attenuation (1/mm) of phantom density 1 in the noise model

    def __post_init__(self):
        for name in ("size", "views", "seeds", "supersample"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if self.size < MIN_SIZE:
            raise ValueError(f"size: expected at least {MIN_SIZE} voxels a side (the centre-slice metrics need "
                             f"them), got {self.size}")
        for name in ("voxel_size_mm", "source_to_isocentre_mm", "isocentre_to_detector_mm", "mtf_voxel_size_mm", "cutoff"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        if self.projector not in ("analytic", "raymarch"):
            raise ValueError(f"projector: expected 'analytic' or 'raymarch', got {self.projector!r}")
        if self.trajectory not in ("circle", "arc"):
            raise ValueError(f"trajectory: expected 'circle' or 'arc', got {self.trajectory!r}")
        if len(self.arc_deg) != 2 or not self.arc_deg[1] > self.arc_deg[0]:
            raise ValueError(f"arc_deg: expected (start, end) with end > start, got {self.arc_deg!r}")
        if self.detector is not None:
            if not (isinstance(self.detector, (tuple, list)) and len(self.detector) == 2
                    and all(_positive_int(n) for n in self.detector)):
                raise ValueError(f"detector: expected two positive integers (nu, nv), got {self.detector!r}")
        if not (isinstance(self.pixel_pitch_mm, (tuple, list)) and len(self.pixel_pitch_mm) == 2
                and all(_positive_number(p) for p in self.pixel_pitch_mm)):
            raise ValueError(f"pixel_pitch_mm: expected two positive numbers (x, y) in mm, got {self.pixel_pitch_mm!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {self.seed!r}")
        if not (isinstance(self.phantom_blur_mm, (int, float)) and not isinstance(self.phantom_blur_mm, bool)
                and math.isfinite(self.phantom_blur_mm) and self.phantom_blur_mm >= 0):
            raise ValueError(f"phantom_blur_mm: expected a non-negative number (Gaussian sigma in mm), "
                             f"got {self.phantom_blur_mm!r}")
        if self.phantom_blur_mm > 0 and self.projector == "analytic":
            raise ValueError("phantom_blur_mm: a blurred phantom has no analytic line integrals; "
                             "use projector='raymarch'")
        if self.ray_steps is not None and not _positive_int(self.ray_steps):
            raise ValueError(f"ray_steps: expected a positive integer, got {self.ray_steps!r}")
        if self.ray_steps is not None:
            from .limits import max_ray_steps

            if self.ray_steps > max_ray_steps((self.size,)):
                raise ValueError(f"ray_steps: expected at most {max_ray_steps((self.size,))} steps per ray for size "
                                 f"{self.size} (cbct.limits.max_ray_steps), got {self.ray_steps}")
        if not isinstance(self.mtf, bool):
            raise ValueError(f"mtf: expected true or false, got {self.mtf!r}")
        if self.cutoff > 1:
            raise ValueError(f"cutoff: expected a fraction of the Nyquist frequency in (0, 1], got {self.cutoff!r}")
        from .fdk import FILTERS, _canonical_filter

        if not isinstance(self.filter, str) or _canonical_filter(self.filter) not in FILTERS:
            raise ValueError(f"filter: expected one of {', '.join(FILTERS)}, got {self.filter!r}")
        if self.mtf_frequencies is not None and not (
                isinstance(self.mtf_frequencies, (tuple, list)) and self.mtf_frequencies
                and all(_positive_number(f) for f in self.mtf_frequencies)):
            raise ValueError(f"mtf_frequencies: expected positive frequencies in lp/mm, got {self.mtf_frequencies!r}")
        if not _positive_int(self.mtf_half_band):
            raise ValueError(f"mtf_half_band: expected a positive integer, got {self.mtf_half_band!r}")
        if isinstance(self.detector_margin_px, bool) or not isinstance(self.detector_margin_px, (int, np.integer)) \
                or self.detector_margin_px < 0:
            raise ValueError(f"detector_margin_px: expected a non-negative integer, got {self.detector_margin_px!r}")
        for name in ("phantom_volume", "device"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, str):
                raise ValueError(f"{name}: expected text, got {value!r}")
        if self.noise_i0 is not None and not (_positive_number(self.noise_i0) and self.noise_i0 <= MAX_NOISE_I0):
            raise ValueError(f"noise_i0: expected unattenuated photons per pixel, a number > 0 and at most "
                             f"{MAX_NOISE_I0:g}, got {self.noise_i0!r}")
        sigma = self.noise_electronic_sigma
        if isinstance(sigma, bool) or not (isinstance(sigma, (int, float, np.integer, np.floating))
                                           and math.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"noise_electronic_sigma: expected a non-negative number of counts, got {sigma!r}")
        if sigma > 0 and self.noise_i0 is None:
            raise ValueError("noise_electronic_sigma: only used with noise_i0 (photon noise); set noise_i0 too")
        if not _positive_number(self.noise_density):
            raise ValueError(f"noise_density: expected the attenuation in 1/mm of phantom density 1, a number > 0, "
                             f"got {self.noise_density!r}")
        if self.noise_density != DEFAULT_NOISE_DENSITY and self.noise_i0 is None:
            raise ValueError("noise_density: only used with noise_i0 (photon noise); set noise_i0 too")
        if self.cases is not None and not (isinstance(self.cases, (tuple, list))
                                           and all(_positive_int(c) for c in self.cases)):
            raise ValueError(f"cases: expected case numbers, got {self.cases!r}")
        table = self.case_table if self.case_table is not None else tuple(default_cases())
        numbers = [c.number for c in table]
        if len(set(numbers)) != len(numbers):
            raise ValueError(f"cases: case numbers must be unique, got {numbers}")
        object.__setattr__(self, "case_table", tuple(table))
        if self.cases is not None:
            unknown = sorted(set(self.cases) - set(numbers))
            if unknown:
                raise ValueError(f"cases: unknown case number(s) {unknown}; defined: {numbers}")
            if not self.cases:
                raise ValueError("cases: expected at least one case")
            repeated = sorted({c for c in self.cases if list(self.cases).count(c) > 1})
            if repeated:
                raise ValueError(f"cases: case number(s) {repeated} given more than once")

    @classmethod
    def full(cls, **overrides) -> "StudyConfig":
        """The dissertation's sizes: 512^3 of 0.5 mm, 360 views of 1014 x 374, 2048 ray steps."""
        base = dict(size=REFERENCE_SIZE, views=REFERENCE_VIEWS, detector=REFERENCE_DETECTOR,
                    ray_steps=REFERENCE_RAY_STEPS)
        base.update(overrides)
        return cls(**base)

    def selected_cases(self) -> list[StudyCase]:
        if self.cases is None:
            return list(self.case_table)
        by_number = {c.number: c for c in self.case_table}
        return [by_number[n] for n in self.cases]

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["case_table"] = [dataclasses.asdict(c) for c in self.case_table]
        return d


# -- configuration files ------------------------------------------------------------------------

_CONFIG_KEYS = {f.name for f in dataclasses.fields(StudyConfig)} - {"case_table"}


def load_config(path: str, **overrides) -> StudyConfig:
    """Read a study TOML file: a ``[study]`` table of :class:`StudyConfig` fields and optional
    ``[[case]]`` tables (``number``, ``name``, ``kind``, ``position_um`` or ``position_mm``,
    ``orientation_deg``, and for ``kind = "robot"`` any ``robots.errors.robot_derived_geometry``
    options).  Cases given in the file are added to Table 5-1's (same number replaces).
    ``overrides`` (e.g. from the command line) win over the file.
    """
    try:
        with open(path, "rb") as fh:
            content = fh.read()
        # a byte-order mark (some editors write one) is not part of the first key
        data = tomllib.loads(content.removeprefix(b"\xef\xbb\xbf").decode("utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: study config file not found") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, expected a study config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file (expected TOML)") from None
    unknown_tables = sorted(set(data) - {"study", "case"})
    if unknown_tables:
        raise ValueError(f"{path}: unknown table(s) {unknown_tables}; expected [study] and [[case]]")
    if not isinstance(data.get("study", {}), dict):
        raise ValueError(f"{path}: 'study' must be a table ([study])")
    study = dict(data.get("study", {}))
    unknown = sorted(set(study) - _CONFIG_KEYS)
    if unknown:
        import difflib

        hint = difflib.get_close_matches(unknown[0], sorted(_CONFIG_KEYS), n=1)
        raise ValueError(f"{path}: [study] unknown key {unknown[0]!r}" + (f" (did you mean {hint[0]!r}?)" if hint else ""))
    for key in ("detector", "pixel_pitch_mm", "cases", "mtf_frequencies"):
        if key in study and isinstance(study[key], list):
            study[key] = tuple(study[key])
    table = {c.number: c for c in default_cases()}
    cases = data.get("case", [])
    if not isinstance(cases, list):
        raise ValueError(f"{path}: 'case' must be an array of tables ([[case]])")
    for k, entry in enumerate(cases):
        try:
            table_case = _case_from_toml(path, k, entry)
        except (TypeError, ValueError) as exc:
            message = str(exc)
            raise ValueError(message if message.startswith(f"{path}:") else f"{path}: [[case]] #{k + 1}: {message}") from None
        table[table_case.number] = table_case
    study["case_table"] = tuple(table[n] for n in sorted(table))
    study.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return StudyConfig(**study)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def _case_from_toml(path: str, k: int, entry: dict) -> StudyCase:
    where = f"{path}: [[case]] #{k + 1}"
    if not isinstance(entry, dict) or "number" not in entry:
        raise ValueError(f"{where}: expected a table with at least 'number'")
    entry = dict(entry)
    number = entry.pop("number")
    if isinstance(number, bool) or not isinstance(number, int) or number < 1:
        raise ValueError(f"{where}: number: expected a positive integer, got {number!r}")
    kind = entry.pop("kind", "uniform")
    name = str(entry.pop("name", f"case {number}"))
    if kind == "uniform":
        if "position_um" in entry and "position_mm" in entry:
            raise ValueError(f"{where}: give position_um or position_mm, not both")
        position = float(entry.pop("position_um")) / 1000.0 if "position_um" in entry else float(entry.pop("position_mm", 0.0))
        orientation = math.radians(float(entry.pop("orientation_deg", 0.0)))
        levers = {key: float(entry.pop(key)) for key in ("source_lever_mm", "detector_lever_mm") if key in entry}
        if entry:
            raise ValueError(f"{where}: unknown key {sorted(entry)[0]!r} for a uniform case (expected number, name, "
                             "kind, position_um/position_mm, orientation_deg, source_lever_mm, detector_lever_mm)")
        return StudyCase(number, name, "uniform", position, orientation, **levers)
    if kind == "robot":
        return StudyCase(number, name, "robot", robot=entry)
    raise ValueError(f"{where}: kind: expected 'uniform' or 'robot', got {kind!r}")


# -- the scan -----------------------------------------------------------------------------------

def detector_covering(grid: VolumeGrid, sid_mm: float, sdd_mm: float, pitch_mm, margin_px: int) -> tuple[int, int]:
    """Smallest detector ``(nu, nv)`` of the given pitch that sees the whole grid from every
    angle of a circular scan about z (flat detector centred on the central ray), plus a margin."""
    lo, hi = grid.bounds_mm
    radius = float(np.max(np.hypot(np.array([lo[0], hi[0]])[:, None], np.array([lo[1], hi[1]])[None, :])))
    half_height = float(max(abs(lo[2]), abs(hi[2])))
    if radius >= sid_mm:
        raise ValueError(f"size: the volume (radius {radius:.1f} mm) reaches the source (SID {sid_mm} mm)")
    half_u = sdd_mm * radius / math.sqrt(sid_mm**2 - radius**2)
    half_v = sdd_mm * half_height / (sid_mm - radius)
    nu = 2 * math.ceil(half_u / pitch_mm[0]) + 2 * margin_px
    nv = 2 * math.ceil(half_v / pitch_mm[1]) + 2 * margin_px
    return nu, nv


def _detector_shape(config: StudyConfig, grid: VolumeGrid) -> tuple[int, int]:
    """``(nu, nv)`` of the study's detector: given, or the smallest one covering the grid."""
    if config.detector is None:
        sid = config.source_to_isocentre_mm
        return detector_covering(grid, sid, sid + config.isocentre_to_detector_mm, config.pixel_pitch_mm,
                                 config.detector_margin_px)
    return tuple(int(n) for n in config.detector)


def memory_estimate(config: StudyConfig) -> int:
    """A lower bound on the host memory (bytes) a study holds at once, computed before any
    work: three float32 copies of one case's projections (projected, noise or filtering copy,
    the filtered views), the per-view geometry (about 0.5 KiB a view: poses, matrices,
    weights) and five volumes (phantom, gold standard, the case, mask, the FDK accumulator)."""
    grid = VolumeGrid(config.size, config.voxel_size_mm)
    nu, nv = _detector_shape(config, grid)
    views = int(config.views)
    return 3 * views * nu * nv * 4 + views * 512 + 5 * int(np.prod(grid.shape, dtype=np.int64)) * 4


def check_memory(config: StudyConfig, available: int | None = None) -> None:
    """Refuse, in one line and before any work, a study that cannot fit the host's memory."""
    from .limits import check_host_memory

    grid = VolumeGrid(config.size, config.voxel_size_mm)
    nu, nv = _detector_shape(config, grid)
    check_host_memory(f"views: {config.views} views of {nu} x {nv} pixels and a {config.size}^3 volume",
                      memory_estimate(config), "use fewer views, a smaller detector or a smaller size",
                      available=available)


def nominal_scan(config: StudyConfig) -> tuple[Geometry, VolumeGrid]:
    """The error-free circular scan and the reconstruction grid of a study."""
    grid = VolumeGrid(config.size, config.voxel_size_mm)
    sid = config.source_to_isocentre_mm
    sdd = sid + config.isocentre_to_detector_mm
    nu, nv = _detector_shape(config, grid)
    if config.trajectory == "circle":
        angles = np.linspace(0.0, 2 * np.pi, config.views, endpoint=False)
    else:
        angles = np.deg2rad(np.linspace(config.arc_deg[0], config.arc_deg[1], config.views))
    return circular_geometry(angles, sid, sdd, config.pixel_pitch_mm, (nv, nu)), grid


def _mtf_scan(config: StudyConfig, nominal: Geometry):
    """The sine phantom, the thin slab of its grid that is reconstructed, and a detector of the
    reference pitch cropped to the rows that slab needs (filtering runs along rows only)."""
    from phantoms import sine_phantom
    from phantoms.sine import DEFAULT_MTF_FREQUENCIES

    freqs = config.mtf_frequencies or DEFAULT_MTF_FREQUENCIES
    sine = sine_phantom(frequencies_lp_per_mm=freqs, voxel_size_mm=config.mtf_voxel_size_mm)
    layout = sine.layout
    band = max(1, config.mtf_half_band)
    z0, z1 = layout.z_index - band, layout.z_index + band + 1
    y0, y1 = layout.y_index - band, layout.y_index + band + 1
    full = sine.grid
    ox, oy, oz = full.origin_mm
    dx, dy, dz = full.voxel_size_mm
    slab = VolumeGrid((z1 - z0, y1 - y0, full.nx), full.voxel_size_mm, (ox, oy + y0 * dy, oz + z0 * dz))
    sid = float(nominal.source_to_isocentre_mm[0])
    sdd = float(nominal.source_to_detector_mm[0])
    nu, _ = detector_covering(slab, sid, sdd, config.pixel_pitch_mm, config.detector_margin_px)
    # rows: the slab's height, plus room for the largest position error (1.8 mm) and tilt
    half_height = 0.5 * (z1 - z0) * dz + 4.0
    lo, hi = slab.bounds_mm
    radius = float(np.max(np.abs([lo[:2], hi[:2]])))
    nv = 2 * math.ceil(sdd * half_height / (sid - radius) / config.pixel_pitch_mm[1]) + 2 * config.detector_margin_px
    angles = np.arctan2(nominal.source[:, 1], nominal.source[:, 0])
    geometry = circular_geometry(angles, sid, sdd, config.pixel_pitch_mm, (nv, nu))
    return sine, slab, (z0, y0), geometry


# -- one realisation ----------------------------------------------------------------------------

def actual_geometry(case: StudyCase, nominal: Geometry, seed: int) -> tuple[Geometry, dict]:
    """The perturbed poses the projector sees for ``case`` and ``seed``."""
    if case.error_free:
        return nominal, {}
    if case.kind == "uniform":
        from robots.errors import apply_uniform_errors, draw_unit_errors

        unit = draw_unit_errors(nominal.n_views, seed)
        return apply_uniform_errors(nominal, unit, case.position_mm, case.orientation_rad,
                                    source_lever_mm=case.source_lever_mm, detector_lever_mm=case.detector_lever_mm), {}
    from robots.errors import robot_derived_geometry

    try:
        actual, info = robot_derived_geometry(nominal, seed=seed, **case.robot)
    except TypeError as exc:
        raise ValueError(f"case {case.number}: robot options: {exc}") from None
    summary = {}
    for key in ("source_error_mm", "detector_error_mm"):
        if key in info:
            err = np.linalg.norm(np.asarray(info[key]), axis=-1)
            summary[key.replace("_mm", "_rms_mm")] = float(np.sqrt(np.mean(err**2)))
            summary[key.replace("_mm", "_max_mm")] = float(err.max())
    return actual, summary


def _metrics(f, f0, mask_slice, mask) -> dict:
    from . import metrics as m

    return {
        "r": m.correlation(f, f0, mask=mask_slice),
        "rms_eq53": m.rms_error_eq53(f, f0, mask=mask),
        "rms": m.rms_error(f, f0, mask=mask),
        "relative_error_percent": m.relative_error_percent(f, f0, mask=mask),
    }


def predicted_jitter_mtf(case: StudyCase, nominal: Geometry, frequencies_lp_per_mm) -> np.ndarray | None:
    """MTF that the position errors of a uniform case predict on their own (no FDK needed).

    A source displaced by ``ds`` and a detector displaced by ``dd`` shift a ray where it crosses
    the isocentre by ``c_s ds_t + c_d dd_t`` with ``c_s = (SDD - SID)/SDD`` and ``c_d = SID/SDD``
    (``_t``: the component across the ray, in the plane of the sine pattern).  A pattern along x is
    reconstructed from the views whose detector rows run along x, where that component is one
    world coordinate, uniform on ``[-b, b]``; averaging ``cos(2 pi f shift)`` over the two
    independent uniform shifts gives ``j0(2 pi f b c_s) j0(2 pi f b c_d)`` with
    ``j0(x) = sin(x)/x``.  Orientation errors that turn the detector about its centre barely move
    the central rays, so they are left out.  With lever arms (``source_lever_mm`` ``L_s``,
    ``detector_lever_mm`` ``L_d``) the turn about the world z axis, uniform on ``[-o, o]`` and
    drawn independently, also moves the focal spot and the detector centre sideways by
    ``L o`` at most (small angles), which adds the factors ``j0(2 pi f o L_s c_s)`` and
    ``j0(2 pi f o L_d c_d)``.  None for robot-derived cases.
    """
    if case.kind != "uniform":
        return None
    sid = float(np.mean(nominal.source_to_isocentre_mm))
    sdd = float(np.mean(nominal.source_to_detector_mm))
    f = np.asarray(frequencies_lp_per_mm, dtype=np.float64)
    c_s, c_d = (sdd - sid) / sdd, sid / sdd
    b, o = case.position_mm, case.orientation_rad
    # np.sinc(x) = sin(pi x) / (pi x), so j0(2 pi f a) = np.sinc(2 f a)
    return (np.sinc(2 * f * b * c_s) * np.sinc(2 * f * b * c_d)
            * np.sinc(2 * f * o * case.source_lever_mm * c_s) * np.sinc(2 * f * o * case.detector_lever_mm * c_d))


# SeedSequence entropy words that set the noise streams apart from the positioning-error draws
# (robots.errors.draw_unit_errors: default_rng(seed)) and the two scans from each other
_NOISE_TAG = 0x6E6F697365  # "noise"
_NOISE_SCANS = {"scan": 1, "mtf": 2}
_NOISE_KEYS = ("noise_i0", "noise_electronic_sigma", "noise_density")


def noise_seed(seed: int, scan: str = "scan") -> int:
    """The :func:`cbct.noise.transmission_noise` seed of study seed ``seed``, for the phantom's
    scan (``"scan"``) or the sine phantom's MTF scan (``"mtf"``): a hash of both, independent of
    the positioning-error draws of the same seed and the same for every case."""
    return int(np.random.SeedSequence([_NOISE_TAG, _NOISE_SCANS[scan], int(seed)]).generate_state(1, np.uint64)[0])


def study_noise(nominal_projections: np.ndarray, config: StudyConfig, seed: int, scan: str = "scan") -> np.ndarray:
    """Seed ``seed``'s transmission noise, in the phantom's line-integral units, that every case of
    a noisy study adds to its noise-free projections (``float32``, the shape of the stack).

    It is drawn on the error-free projections ``p`` (the same bits whichever case asks for it;
    recomputed per case x seed, about a second at the default size, rather than held for every
    seed): ``transmission_noise(D p, noise_i0,
    seed=noise_seed(seed, scan), electronic_sigma=...) / D - p`` with ``D = noise_density`` (the
    attenuation in 1/mm of density 1).  Case 1 (no positioning error) therefore gets exactly
    transmission noise of its own projections, and every case at a seed gets the same noise, so
    differences between cases are positioning error, not noise sampling (common random numbers,
    as for the error draws).  The price: an error case's noise has the Poisson statistics of the
    nominal ray through each pixel rather than of its shifted ray, which differ only where the
    shift crosses an edge (a second-order effect on the metrics).  Calling ``transmission_noise``
    on each case's own projections with one seed would not share the noise: numpy's Poisson
    sampler uses a varying number of random numbers per draw, so the streams part as soon as the
    expected counts differ.
    """
    from .noise import transmission_noise

    density = np.float32(config.noise_density)
    scaled = np.multiply(nominal_projections, density, dtype=np.float32)
    noise = transmission_noise(scaled, config.noise_i0, seed=noise_seed(seed, scan),
                               electronic_sigma=config.noise_electronic_sigma)
    noise -= scaled
    noise /= density
    return noise


class _Progress:
    """Maps per-task progress onto one overall bar (tasks x fractions)."""

    def __init__(self, bar, n_tasks: int):
        self.bar, self.n_tasks, self.task = bar, max(1, n_tasks), 0
        self.scale = 1000

    def stage(self, done, total):
        if self.bar is not None and total:
            self.bar(int(self.scale * (self.task + min(1.0, done / total)) / self.n_tasks), self.scale)

    def next(self):
        self.task = min(self.task + 1, self.n_tasks)
        if self.bar is not None:
            self.bar(int(self.scale * self.task / self.n_tasks), self.scale)


# -- the study ----------------------------------------------------------------------------------

def run_study(config: StudyConfig, out_dir: str, *, resume: bool = False, progress=None,
              log: Callable[[str], None] | None = None) -> dict:
    """Run the study and write its outputs under ``out_dir``; returns the ``results.json`` dict.

    ``progress(done, total)`` gets the overall progress; ``log(line)`` gets a line per finished
    case x seed.  With ``resume=True``, case x seed results already in ``out_dir/partial`` (from
    an interrupted run with the same configuration) are reused.
    """
    from . import fdk, forward_project
    from . import metrics as m
    from .device import resolve_device

    check_memory(config)  # before anything is allocated or written
    device = resolve_device(config.device)
    log = log or (lambda line: None)
    out_dir = os.path.abspath(out_dir)
    partial_dir = os.path.join(out_dir, "partial")
    os.makedirs(partial_dir, exist_ok=True)
    from .io import remove_leftover_temporaries

    remove_leftover_temporaries(partial_dir, ".npz")  # what a killed run's partial writes left
    fingerprint = _fingerprint(config)

    nominal, grid = nominal_scan(config)
    cases = config.selected_cases()
    robot_cases = [c.number for c in cases if c.kind == "robot"]
    if robot_cases and config.trajectory != "arc":
        raise ValueError(f"case {robot_cases[0]}: robot-derived errors need views the robots can reach; the full circle "
                         "takes the source over the table, so use trajectory = 'arc' (a short scan)")
    seeds = [config.seed + k for k in range(config.seeds)]
    noisy = config.noise_i0 is not None
    # an error-free case is the gold standard itself, once; with noise it is the noise floor, per seed
    tasks = [(c, s) for c in cases for s in (seeds if noisy or not c.error_free else seeds[:1])]
    tracker = _Progress(progress, len(tasks) + 1)
    started = time.perf_counter()

    # the phantom and the gold standard (error-free reconstruction)
    phantom, phantom_volume = _phantom(config, grid, device)
    mask = m.fov_mask(grid, nominal, margin_px=1.0)
    centre = grid.nz // 2
    mask_slice = mask[centre]
    if not mask_slice.any():
        raise ValueError("detector: the field of view misses the centre slice; enlarge the detector")
    recon_kwargs = dict(filter=config.filter, cutoff=config.cutoff, device=device)

    def project(geometry, stage):
        if phantom is not None and config.projector == "analytic":
            return phantom.line_integrals(geometry, device=device, progress=stage)
        steps = config.ray_steps or 2 * max(grid.shape)
        return forward_project(phantom_volume, geometry, grid, method="raymarch", n_steps=steps,
                               device=device, progress=stage)

    sine = None
    if config.mtf:
        sine, slab, (z0, y0), mtf_geometry = _mtf_scan(config, nominal)

    nominal_projections = {}  # scan -> the error-free projections the noise is drawn on (noisy runs)

    def nominal_of(scan):
        if scan not in nominal_projections:
            nominal_projections[scan] = (project(nominal, None) if scan == "scan"
                                         else sine.line_integrals(mtf_geometry, device=device))
        return nominal_projections[scan]

    def mtf_of(actual_mtf_geometry, stage, noise_seed_of=None):
        projections = sine.line_integrals(actual_mtf_geometry, device=device, progress=stage)
        if noise_seed_of is not None:
            projections += study_noise(nominal_of("mtf"), config, noise_seed_of, "mtf")
        rec = fdk(projections, mtf_geometry, slab, **recon_kwargs)
        full = np.zeros(sine.grid.shape, dtype=np.float32)
        full[z0 : z0 + slab.nz, y0 : y0 + slab.ny, :] = rec
        return m.mtf(full, sine.layout, reference=sine.volume, half_band=config.mtf_half_band), rec

    gold_path = os.path.join(partial_dir, "gold.npz")
    gold = _load_npz(gold_path, fingerprint, lambda a: _check_gold(a, grid, sine is not None)) if resume else None
    if gold is None:
        gold_projections = project(nominal, tracker.stage)
        if noisy:
            nominal_projections["scan"] = gold_projections
        gold_volume = fdk(gold_projections, nominal, grid, **recon_kwargs)
        gold = {"volume": gold_volume}
        if sine is not None:
            gold_mtf, gold_mtf_slab = mtf_of(mtf_geometry, None)
            gold["mtf"] = gold_mtf.mtf
            gold["mtf_slab"] = gold_mtf_slab
        _save_npz(gold_path, fingerprint, gold)
    gold_volume = gold["volume"]
    tracker.next()

    records = []
    centre_slices = {}
    for case, seed in tasks:
        key = f"case{case.number}_seed{seed}"
        path = os.path.join(partial_dir, key + ".npz")
        saved = _load_npz(path, fingerprint, lambda a: _check_case(a, grid, sine is not None, case.number, seed)) if resume else None
        if saved is None:
            t0 = time.perf_counter()
            actual, info = actual_geometry(case, nominal, seed)
            projections = project(actual, tracker.stage)
            if not np.all(np.isfinite(projections)):
                raise RuntimeError(f"case {case.number}, seed {seed}: projections contain non-finite values")
            if noisy:
                projections += study_noise(nominal_of("scan"), config, seed)
            volume = fdk(projections, nominal, grid, **recon_kwargs)
            record = {
                "case": case.number, "seed": seed,
                "vs_gold": _metrics(volume, gold_volume, mask_slice, mask),
                "vs_phantom": _metrics(volume, phantom_volume, mask_slice, mask),
                "errors": info,
            }
            if sine is not None:
                mtf_actual, _ = actual_geometry(case, mtf_geometry, seed)
                result, _ = mtf_of(mtf_actual, None, seed if noisy else None)
                record["mtf"] = [float(v) for v in result.mtf]
                record["mtf_raw"] = [float(v) for v in result.raw]
            record["seconds"] = seconds_since(t0)  # compute time: a first run's kernel compilation excluded
            saved = {"record": np.array(json.dumps(record)), "centre": volume[centre],
                     "profile_row": volume[centre, grid.ny // 2 + _profile_offset(grid)]}
            _save_npz(path, fingerprint, saved)
        record = json.loads(str(saved["record"]))
        records.append(record)
        if seed == seeds[0]:
            centre_slices[case.number] = np.asarray(saved["centre"])
        g = record["vs_gold"]
        log(f"case {case.number} seed {seed}: r={g['r']:.6f} RMSe(eq5.3)={g['rms_eq53']:.3g} "
            f"RMS={g['rms']:.4g} e={g['relative_error_percent']:.3f}%")
        tracker.next()

    results = _summarise(config, cases, records, gold, grid, nominal, device, seconds_since(started))
    _write_outputs(out_dir, config, results, records, centre_slices, gold_volume, phantom_volume, grid, sine)
    return results


def _profile_offset(grid: VolumeGrid) -> int:
    """Row of the centre slice for the line profiles: through the three small ellipsoids of the
    Shepp-Logan phantom (y = -0.605 of the half-width), as in Fig. 5-2."""
    return int(round(-0.605 * grid.ny / 2))


def _phantom(config: StudyConfig, grid: VolumeGrid, device):
    """The analytic phantom (None for a loaded or blurred volume) and its voxel volume on ``grid``."""
    phantom, volume = _unblurred_phantom(config, grid, device)
    if config.phantom_blur_mm > 0:
        from scipy.ndimage import gaussian_filter

        # a clinical head CT volume is band-limited by its scanner (in-plane PSF FWHM about 1 mm,
        # slices 1-5 mm): sigma 0.5-1 mm; the gold standard and every case see the same volume
        sigma_voxels = [config.phantom_blur_mm / h for h in grid.voxel_size_mm[::-1]]  # (z, y, x)
        return None, gaussian_filter(volume, sigma_voxels, mode="constant").astype(np.float32)
    return phantom, volume


def _unblurred_phantom(config: StudyConfig, grid: VolumeGrid, device):
    if config.phantom_volume:
        from .io import read_volume

        volume, vol_grid = read_volume(config.phantom_volume, grid=grid)
        if tuple(volume.shape) != grid.shape:
            raise ValueError(f"phantom_volume: {config.phantom_volume} has shape {volume.shape}, "
                             f"expected {grid.shape} for size {config.size}")
        if config.projector == "analytic":
            raise ValueError("projector: a loaded phantom volume has no analytic line integrals; use projector='raymarch'")
        return None, np.asarray(volume, dtype=np.float32)
    from phantoms import shepp_logan_3d

    fov = grid.nx * grid.voxel_size_mm[0]
    phantom = shepp_logan_3d(fov_mm=fov)
    return phantom, phantom.voxelize(grid, supersample=config.supersample, device=device)


def _fingerprint(config: StudyConfig) -> str:
    import hashlib

    d = config.to_dict()
    if config.noise_i0 is None:  # noise-free: the fingerprint from before the noise options, so those runs resume
        for key in _NOISE_KEYS:
            d.pop(key)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _save_npz(path: str, fingerprint: str, arrays: dict) -> None:
    from .io import atomic_write

    with atomic_write(path, "wb") as fh:
        np.savez(fh, fingerprint=np.array(fingerprint), **arrays)


def _load_npz(path: str, fingerprint: str, check: Callable[[dict], None] | None = None):
    """The arrays of a partial result saved by :func:`_save_npz` for this configuration, or
    None when there is none to reuse: absent, of another configuration, or damaged in any way
    (empty, truncated, bit-flipped, not an npz, or missing what ``check(arrays)`` -- which
    raises on a bad entry -- looks for).  A damaged partial file is recomputed and replaced."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if "fingerprint" not in data.files or str(data["fingerprint"]) != fingerprint:
                return None
            arrays = {k: data[k] for k in data.files}
        if check is not None:
            check(arrays)
        return arrays
    except Exception:  # noqa: BLE001 - zipfile.BadZipFile, EOFError, zlib.error, KeyError, ...: all mean damaged
        return None


def _check_gold(arrays: dict, grid: VolumeGrid, mtf: bool) -> None:
    if arrays["volume"].shape != grid.shape or arrays["volume"].dtype.kind != "f":
        raise ValueError("gold volume of the wrong shape")
    if mtf:
        arrays["mtf"], arrays["mtf_slab"]  # noqa: B018 - a KeyError marks the file damaged


def _check_case(arrays: dict, grid: VolumeGrid, mtf: bool, number: int, seed: int) -> None:
    record = json.loads(str(arrays["record"]))
    if record["case"] != number or record["seed"] != seed or not isinstance(record["errors"], dict):
        raise ValueError("another case's record")
    float(record["seconds"])
    for key in METRIC_NAMES:
        float(record["vs_gold"][key]), float(record["vs_phantom"][key])
    if mtf:
        record["mtf"], record["mtf_raw"]  # noqa: B018
    if arrays["centre"].shape != grid.shape[1:] or arrays["profile_row"].shape != (grid.nx,):
        raise ValueError("centre slice or profile of the wrong shape")


def _stats(values: Sequence[float]) -> dict:
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
            "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def _summarise(config, cases, records, gold, grid, nominal, device, seconds) -> dict:
    from . import __version__

    try:
        import warp

        warp_version = warp.config.version
    except Exception:  # pragma: no cover
        warp_version = None
    from .device import init_warp

    wp = init_warp()
    out_cases = []
    for case in cases:
        mine = [r for r in records if r["case"] == case.number]
        entry = {
            "case": case.number,
            "name": case.name,
            "kind": case.kind,
            "description": case.describe(),
            "position_mm": case.position_mm,
            "orientation_deg": math.degrees(case.orientation_rad),
            "source_lever_mm": case.source_lever_mm,
            "detector_lever_mm": case.detector_lever_mm,
            "seeds": [r["seed"] for r in mine],
            "vs_gold": {k: _stats([r["vs_gold"][k] for r in mine]) for k in METRIC_NAMES},
            "vs_phantom": {k: _stats([r["vs_phantom"][k] for r in mine]) for k in METRIC_NAMES},
        }
        if case.kind == "robot":
            entry["robot"] = case.robot
            entry["errors"] = {k: _stats([r["errors"][k] for r in mine]) for k in mine[0]["errors"]}
        if "mtf" in mine[0]:
            curves = np.array([r["mtf"] for r in mine])
            entry["mtf"] = {"mean": curves.mean(axis=0).tolist(),
                            "std": (curves.std(axis=0, ddof=1) if len(mine) > 1 else 0 * curves[0]).tolist()}
            from phantoms.sine import DEFAULT_MTF_FREQUENCIES

            predicted = predicted_jitter_mtf(case, nominal, config.mtf_frequencies or DEFAULT_MTF_FREQUENCIES)
            if predicted is not None:
                entry["mtf"]["predicted_from_errors"] = predicted.tolist()
        out_cases.append(entry)
    freqs = None
    if config.mtf:
        from phantoms.sine import DEFAULT_MTF_FREQUENCIES

        freqs = list(config.mtf_frequencies or DEFAULT_MTF_FREQUENCIES)
    return {
        "configuration": config.to_dict(),
        "scan": {"volume_shape": list(grid.shape), "voxel_size_mm": list(grid.voxel_size_mm),
                 "views": nominal.n_views, "detector": [nominal.nu, nominal.nv],
                 "pixel_pitch_mm": list(config.pixel_pitch_mm)},
        "software": {"cbct": __version__, "warp": warp_version, "numpy": np.__version__,
                     "python": platform.python_version()},
        "device": {"name": device, "description": wp.get_device(device).name},
        "seconds": seconds,
        "mtf_frequencies_lp_per_mm": freqs,
        "gold_mtf": [float(v) for v in gold["mtf"]] if "mtf" in gold else None,
        "noise": _noise_summary(config),
        "cases": out_cases,
    }


def _noise_summary(config: StudyConfig) -> dict | None:
    """What results.json records about the projection noise (None: noise-free projections)."""
    if config.noise_i0 is None:
        return None
    from .noise import DEFAULT_MIN_COUNTS

    return {
        "model": "transmission: counts = Poisson(i0 exp(-D p)) + Normal(0, electronic_sigma^2), "
                 "noisy D p = -log(max(counts, min_counts) / i0), D = density_per_mm (cbct.noise.transmission_noise); "
                 "drawn on the error-free projections and added to every case's (cbct.study.study_noise); "
                 "the gold standard is noise-free",
        "i0": float(config.noise_i0),
        "electronic_sigma": float(config.noise_electronic_sigma),
        "density_per_mm": float(config.noise_density),
        "min_counts": DEFAULT_MIN_COUNTS,
        "seeds": "study seed s -> cbct.study.noise_seed(s, 'scan') and noise_seed(s, 'mtf'), the same for every case",
    }


# -- outputs ------------------------------------------------------------------------------------

def _write_outputs(out_dir, config, results, records, centre_slices, gold_volume, phantom_volume, grid, sine):
    from .io import atomic_write

    with atomic_write(os.path.join(out_dir, "results.json"), "w") as fh:
        json.dump(results, fh, indent=2)
    buf = io.StringIO()
    writer = csv.writer(buf)
    freqs = results["mtf_frequencies_lp_per_mm"] or []
    # the noise level of every row (empty: noise-free projections), so pooled CSVs stay apart
    noise = results.get("noise") or {}
    noise_cells = [repr(noise["i0"]) if noise else "", repr(noise["electronic_sigma"]) if noise else ""]
    header = ["case", "seed", "noise_i0", "noise_electronic_sigma"]
    header += [f"{ref}_{k}" for ref in ("vs_gold", "vs_phantom") for k in METRIC_NAMES]
    header += [f"mtf_{f:g}" for f in freqs]
    writer.writerow(header)
    for r in records:
        row = [r["case"], r["seed"]] + noise_cells
        row += [repr(r[ref][k]) for ref in ("vs_gold", "vs_phantom") for k in METRIC_NAMES]
        row += [repr(v) for v in r.get("mtf", [])]
        writer.writerow(row)
    with atomic_write(os.path.join(out_dir, "results.csv"), "w") as fh:
        fh.write(buf.getvalue())
    figures = _figures(out_dir, results, centre_slices, gold_volume, phantom_volume, grid)
    with atomic_write(os.path.join(out_dir, "report.md"), "w") as fh:
        fh.write(report_markdown(results, figures))


def _figures(out_dir, results, centre_slices, gold_volume, phantom_volume, grid) -> dict:
    """Write the PNG figures; returns {name: file} for those written."""
    from .io import atomic_write

    written = {}
    centre = grid.nz // 2
    lo = float(np.percentile(phantom_volume[centre], 1))
    hi = float(np.percentile(phantom_volume[centre], 99.5))
    cases = [c["case"] for c in results["cases"]]

    def to_png(image, vmin, vmax):
        scaled = np.clip((np.asarray(image, dtype=np.float64) - vmin) / (vmax - vmin or 1.0), 0, 1)
        return (scaled * 255 + 0.5).astype(np.uint8)[::-1]  # y up

    try:
        import imageio.v3 as iio

        tiles = [to_png(centre_slices[c], lo, hi) for c in cases if c in centre_slices]
        if tiles:
            name = "slices.png"
            with atomic_write(os.path.join(out_dir, name), "wb") as fh:
                iio.imwrite(fh, np.concatenate(tiles, axis=1), extension=".png")
            written["slices"] = name
        errs = [centre_slices[c] - gold_volume[centre] for c in cases if c in centre_slices]
        if errs:
            span = max(float(np.max(np.abs(e))) for e in errs) or 1.0
            name = "error_maps.png"
            with atomic_write(os.path.join(out_dir, name), "wb") as fh:
                iio.imwrite(fh, np.concatenate([to_png(e, -span, span) for e in errs], axis=1), extension=".png")
            written["error_maps"] = name
            written["error_span"] = span
    except ImportError:  # pragma: no cover - imageio is a dependency
        pass

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return written
    row = grid.ny // 2 + _profile_offset(grid)
    x = grid.axes_mm()[0]
    fig, axes = plt.subplots(len(cases), 1, figsize=(7, 1.8 * len(cases)), sharex=True, squeeze=False)
    for ax, c in zip(axes[:, 0], cases):
        if c in centre_slices:
            ax.plot(x, phantom_volume[centre, row], color="0.6", lw=1, label="phantom")
            ax.plot(x, centre_slices[c][row], lw=1, label=f"case {c}")
            ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("x (mm)")
    fig.suptitle(f"Line profiles, centre slice, row y = {grid.axes_mm()[1][row]:.1f} mm (Fig. 5-3)")
    fig.tight_layout()
    written["profiles"] = _save_figure(fig, out_dir, "profiles.png")
    plt.close(fig)
    if results["mtf_frequencies_lp_per_mm"]:
        freqs = results["mtf_frequencies_lp_per_mm"]
        fig, ax = plt.subplots(figsize=(6, 4))
        for c in results["cases"]:
            if "mtf" in c:
                line = ax.errorbar(freqs, c["mtf"]["mean"], yerr=c["mtf"]["std"], marker="o", ms=3, capsize=2,
                                   label=f"case {c['case']}: {c['description']}")
                if c["mtf"].get("predicted_from_errors") and min(c["mtf"]["predicted_from_errors"]) < 1:
                    ax.plot(freqs, c["mtf"]["predicted_from_errors"], ls="--", lw=0.8, color=line[0].get_color())
        ax.set_xlabel("spatial frequency (lp/mm)")
        ax.set_ylabel("MTF (eq. 5.1, normalised by the phantom)")
        ax.set_ylim(0, 1.1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title("MTF for each case (Fig. 5-1); dashed: predicted from the errors"
                     + (" (ignoring noise)" if results.get("noise") else ""))
        fig.tight_layout()
        written["mtf"] = _save_figure(fig, out_dir, "mtf.png")
        plt.close(fig)
    return written


def _save_figure(fig, out_dir, name) -> str:
    from .io import atomic_write

    with atomic_write(os.path.join(out_dir, name), "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    return name


# Table 5-2 of the dissertation (head CT phantom, 512^3, one realisation): RMSe (eq. 5.3), e %, r.
TABLE_5_2 = {1: (0.0, 0.0, 1.0), 2: (3.6997, 0.392, 0.999485), 3: (6.48125, 0.798, 0.998217),
             4: (4.82475, 0.551, 0.999077), 5: (6.95376, 0.985, 0.998001), 6: (18.7668, 5.412, 0.980662)}


def ordering_verdict(a: dict, b: dict, strict: bool = True) -> str:
    """Whether the mean of ``a`` is below (``strict``) or at most (not ``strict``) the mean of
    ``b``, for summaries ``{"mean", "std", "n"}`` over seeds: ``"holds"``, ``"does not hold"``,
    or, when both have several seeds and the means differ by no more than two standard errors
    of their difference, ``"is within the seeds' spread (2 s.e. = ...)"``: the seeds cannot
    tell the order apart."""
    diff = b["mean"] - a["mean"]
    if a.get("n", 1) > 1 and b.get("n", 1) > 1:
        se = float(np.sqrt(a["std"] ** 2 / a["n"] + b["std"] ** 2 / b["n"]))
        if abs(diff) <= 2 * se and se > 0:
            return f"is within the seeds' spread (2 s.e. = {2 * se:.3g})"
    return "holds" if (diff > 0 if strict else diff >= 0) else "does not hold"


def report_markdown(results: dict, figures: dict) -> str:
    """The study report: a Table 5-2-style table, the figures, a sentence per case, and how
    the numbers compare with the dissertation's."""
    cfg = results["configuration"]
    scan = results["scan"]
    lines = ["# Positioning-error sensitivity study", ""]
    lines.append(
        f"FDK ({cfg['filter']} filter) of a {'x'.join(map(str, scan['volume_shape'][::-1]))} "
        f"{'Shepp-Logan' if not cfg.get('phantom_volume') else 'loaded'} volume of {scan['voxel_size_mm'][0]:g} mm voxels"
        + (f" (band-limited by a Gaussian of sigma {cfg['phantom_blur_mm']:g} mm)" if cfg.get("phantom_blur_mm") else "")
        + f" from {scan['views']} views on a circle, "
        f"detector {scan['detector'][0]} x {scan['detector'][1]} of {scan['pixel_pitch_mm'][0]:g} x "
        f"{scan['pixel_pitch_mm'][1]:g} mm, SID {cfg['source_to_isocentre_mm']:g} mm, isocentre to detector "
        f"{cfg['isocentre_to_detector_mm']:g} mm. Projections: "
        + ("exact analytic line integrals" if cfg["projector"] == "analytic" else f"voxel ray-marching") +
        f" through the actual (perturbed) poses; reconstruction with the nominal poses. "
        f"{cfg['seeds']} seed(s) per case (mean +- standard deviation); device {results['device']['description']}; "
        f"{results['seconds']:.0f} s in all."
    )
    noise = results.get("noise")
    if noise:
        lines.append("")
        lines.append(_noise_paragraph(noise))
    lines += ["", "## Table 5-2: errors against the error-free reconstruction (gold standard"
              + (", noise-free; case 1 is the noise floor)" if noise else ")"), ""]
    lines.append("| case | errors | RMSe (eq. 5.3) | RMS | e (%) | r (centre slice) |")
    lines.append("|---|---|---|---|---|---|")
    for c in results["cases"]:
        g = c["vs_gold"]
        lines.append(f"| {c['case']} | {c['description']} | {_pm(g['rms_eq53'])} | {_pm(g['rms'])} | "
                     f"{_pm(g['relative_error_percent'], '.3f')} | {_pm(g['r'], '.6f')} |")
    lines += ["", "## Errors against the phantom itself", ""]
    lines.append("| case | RMS | e (%) | r (centre slice) |")
    lines.append("|---|---|---|---|")
    for c in results["cases"]:
        p = c["vs_phantom"]
        lines.append(f"| {c['case']} | {_pm(p['rms'])} | {_pm(p['relative_error_percent'], '.3f')} | {_pm(p['r'], '.6f')} |")
    freqs = results["mtf_frequencies_lp_per_mm"]
    if freqs:
        lines += ["", "## MTF (eq. 5.1, normalised by the phantom's own modulation)", ""]
        lines.append("| case | " + " | ".join(f"{f:g}" for f in freqs) + " |")
        lines.append("|---|" + "---|" * len(freqs))
        for c in results["cases"]:
            if "mtf" in c:
                lines.append(f"| {c['case']} | " + " | ".join(f"{v:.3f}" for v in c["mtf"]["mean"]) + " |")
        predicted = [c for c in results["cases"] if "mtf" in c and "predicted_from_errors" in c["mtf"]
                     and min(c["mtf"]["predicted_from_errors"]) < 1]
        if predicted:
            lines += ["", "Predicted from the position errors (and lever arms) alone (rays jittered at the isocentre by "
                      "`c_s ds + c_d dd`, uniform; see `cbct.study.predicted_jitter_mtf`):", ""]
            lines.append("| case | " + " | ".join(f"{f:g}" for f in freqs) + " |")
            lines.append("|---|" + "---|" * len(freqs))
            for c in predicted:
                lines.append(f"| {c['case']} | " + " | ".join(f"{v:.3f}" for v in c["mtf"]["predicted_from_errors"]) + " |")
        if noise:
            lines += ["", "With photon noise the measured MTF carries the noise too, and the prediction ignores it: "
                      "eq. 5.1 takes the maximum and minimum of each noisy profile, which noise pushes apart, so noise "
                      "raises the measured modulation (most where the true modulation is small) rather than lowering "
                      "it. Case 1's MTF (no positioning error, noise alone) shows by how much; only losses well beyond "
                      "that spread are the positioning error's."]
    lines += ["", "## Figures", ""]
    for key, title in (("mtf", "MTF vs spatial frequency (Fig. 5-1)"), ("profiles", "Line profiles (Fig. 5-3)"),
                       ("slices", "Centre slices, cases left to right (Fig. 5-4)"),
                       ("error_maps", "Error maps against the gold standard, cases left to right")):
        if key in figures:
            lines.append(f"![{title}]({figures[key]})")
            lines.append("")
            if key == "error_maps":
                lines.append(f"Grey is zero; black and white are -+{figures['error_span']:.3g}.")
                lines.append("")
    lines += ["## Case by case", ""]
    for c in results["cases"]:
        lines.append("- " + _sentence(c, results))
    lines += ["", "## Comparison with the dissertation (Table 5-2)", ""]
    lines += _comparison(results)
    return "\n".join(lines) + "\n"


def _pm(stats: dict, fmt: str = ".4g") -> str:
    if stats["n"] > 1:
        return f"{stats['mean']:{fmt}} +- {stats['std']:.2g}"
    return f"{stats['mean']:{fmt}}"


def _noise_paragraph(noise: dict) -> str:
    sigma = noise["electronic_sigma"]
    return (f"Photon noise: every case's projections, case 1 included, carry transmission noise before FDK -- Poisson "
            f"counts of i0 = {noise['i0']:g} photons per pixel without attenuation"
            + (f" plus Gaussian electronic noise of sigma {sigma:g} counts" if sigma else "")
            + f", then -log (counts below {noise['min_counts']:g} raised to it), with the phantom's density 1 "
            f"attenuating {noise['density_per_mm']:g}/mm. At each seed every case carries the same noise (drawn on the "
            "error-free projections, `cbct.study.study_noise`), so differences between cases are positioning error, "
            "not noise sampling. The gold standard stays the noise-free, error-free reconstruction: case 1 is the noise "
            "floor, and a positioning error is visible above quantum noise where its case clearly exceeds it.")


def _is_error_free(c: dict) -> bool:
    return c["kind"] == "uniform" and c["position_mm"] == 0 and c["orientation_deg"] == 0


def _sentence(c: dict, results: dict) -> str:
    g = c["vs_gold"]
    noise = results.get("noise")
    phantom = (f"against the phantom it has r = {c['vs_phantom']['r']['mean']:.6f} and "
               f"e = {c['vs_phantom']['relative_error_percent']['mean']:.2f}%")
    if _is_error_free(c) and noise:
        text = (f"Case {c['case']} ({c['name']}) has no positioning error, only photon noise: it is the noise floor, "
                f"r = {g['r']['mean']:.6f}, RMS {g['rms']['mean']:.4g} and e = {g['relative_error_percent']['mean']:.3f}% "
                f"against the noise-free gold standard")
        if "mtf" in c and results.get("gold_mtf"):
            shift = np.asarray(c["mtf"]["mean"]) - np.asarray(results["gold_mtf"])
            text += f"; noise moves its MTF by {shift.min():+.3f} to {shift.max():+.3f} from the noise-free one"
        return text + f"; {phantom}, the error of noise, FDK and discretisation."
    if _is_error_free(c):
        return (f"Case {c['case']} ({c['name']}) is the gold standard itself (r = 1, RMSe 0); {phantom}, "
                "the error of FDK and discretisation alone.")
    text = (f"Case {c['case']} ({c['description']}): r = {g['r']['mean']:.6f}, "
            f"e = {g['relative_error_percent']['mean']:.3f}% of the gold standard")
    if noise:
        floor = next((f for f in results["cases"] if _is_error_free(f)), None)
        if floor is None or not floor["vs_gold"]["rms"]["mean"] > 0:
            text += " (with noise; run the error-free case 1 too for the noise floor)"
        else:
            rms, rms0 = g["rms"]["mean"], floor["vs_gold"]["rms"]["mean"]
            alone = math.sqrt(max(rms**2 - rms0**2, 0.0))
            text += (f"; its RMS {rms:.4g} is {rms / rms0:.3g}x the noise floor's {rms0:.4g} (case {floor['case']}): "
                     f"adding in quadrature, the positioning error alone is about {alone:.3g}, "
                     f"{alone / rms0:.2g}x the noise")
    if "mtf" in c and results.get("gold_mtf"):
        drop = np.asarray(results["gold_mtf"]) - np.asarray(c["mtf"]["mean"])
        text += f"; the MTF is at most {drop.max():.3f} below the error-free one"
        if noise:
            text += " (noise included)"
    return text + "."


def _comparison(results: dict) -> list[str]:
    by_case = {c["case"]: c for c in results["cases"]}
    lines = ["Ours are on the Shepp-Logan phantom at the scale given above, theirs on a 512^3 cranial CT scan "
             "with one realisation per case, so compare orderings and magnitudes, not digits."
             + (" Theirs are noise-free; ours include the photon noise (case 1's noise floor)." if results.get("noise") else ""),
             ""]
    lines.append("| case | ours: e (%) | theirs: e (%) | ours: 1 - r | theirs: 1 - r |")
    lines.append("|---|---|---|---|---|")
    for n in sorted(by_case):
        if n in TABLE_5_2:
            g = by_case[n]["vs_gold"]
            _, e_theirs, r_theirs = TABLE_5_2[n]
            lines.append(f"| {n} | {g['relative_error_percent']['mean']:.3f} | {e_theirs:.3f} | "
                         f"{1 - g['r']['mean']:.2e} | {1 - r_theirs:.2e} |")
    checks = []
    stats = {n: by_case[n]["vs_gold"]["relative_error_percent"] for n in by_case}
    e = {n: stats[n]["mean"] for n in by_case}

    def verdict(a, b, claim, strict=True):
        if a in e and b in e:
            outcome = ordering_verdict(stats[a], stats[b], strict)
            checks.append(f"- {claim}: case {a} {e[a]:.3f}% vs case {b} {e[b]:.3f}% -> {outcome} here "
                          "(it holds in Table 5-2).")

    verdict(2, 3, "More position error is worse (2 < 3)")
    verdict(4, 5, "More position error is worse (4 < 5)")
    verdict(2, 4, "Adding orientation error does not help (2 <= 4)", strict=False)
    verdict(3, 5, "Adding orientation error does not help (3 <= 5)", strict=False)
    verdict(4, 3, "Going from 500 to 1000 um costs more than adding 0.1 deg (4 < 3)")
    if 6 in e:
        worst = max(e, key=e.get)
        checks.append(f"- The uncalibrated case 6 is {'the worst' if worst == 6 else 'not the worst'} "
                      f"({e[6]:.3f}%; in Table 5-2 it is the worst at 5.41%).")
    calibrated = [n for n in (2, 3, 4, 5) if n in by_case]
    if calibrated:
        rmin = min(by_case[n]["vs_gold"]["r"]["mean"] for n in calibrated)
        checks.append(f"- Calibrated-robot cases {', '.join(map(str, calibrated))} keep r >= {rmin:.5f} "
                      "(Table 5-2: >= 0.998).")
    if 6 in e and 2 in e and e[2] > 0:
        checks.append(f"- Case 6 over case 2 relative error: {e[6] / e[2]:.1f}x here, {5.412 / 0.392:.1f}x in Table 5-2.")
    notes = ["", "Why our errors are larger than Table 5-2's: each position error moves every ray of a view where it "
             "crosses the isocentre by a random amount of the order of the bound (for +-500 um about +-0.5 mm, more "
             "than a detector pixel), which blurs and streaks sharp edges. The modified Shepp-Logan phantom has "
             "ideal step edges of contrast 0.8-1.0 (its exact line integrals are not band-limited), so the error "
             "concentrates on the skull; a clinical head CT volume, forward-projected through its voxels as in the "
             "dissertation, has softer edges and much air around the head, which both lower e and raise r. "
             "To see the effect, band-limit the phantom like a clinical CT volume: `--projector raymarch "
             "--phantom-blur 0.5` (a Gaussian of sigma 0.5 mm, FWHM 1.2 mm)."]
    freqs = results.get("mtf_frequencies_lp_per_mm") or []
    for n in (2, 3):
        c = by_case.get(n)
        if c and "mtf" in c and c["mtf"].get("predicted_from_errors") and freqs:
            k = int(np.argmin(np.abs(np.asarray(freqs) - 0.5)))
            notes.append("")
            if results.get("noise"):
                notes.append(f"Without noise the MTF loss is what the error distribution predicts with no reconstruction at "
                             f"all; here, with photon noise, for case {n} at {freqs[k]:g} lp/mm the measured MTF is "
                             f"{c['mtf']['mean'][k]:.3f} and the jitter prediction (which ignores noise) "
                             f"{c['mtf']['predicted_from_errors'][k]:.3f}; case 1 shows what noise alone does to eq. 5.1 "
                             "(the dissertation reports losses of about 0.1 through most of the band for cases 2-5, "
                             "without noise).")
                break
            notes.append(f"The MTF loss is what the error distribution predicts with no reconstruction at all: for case {n} at "
                         f"{freqs[k]:g} lp/mm the measured MTF is {c['mtf']['mean'][k]:.3f} and the jitter prediction "
                         f"{c['mtf']['predicted_from_errors'][k]:.3f} (the dissertation reports losses of about 0.1 "
                         "through most of the band for cases 2-5).")
            break
    return lines + [""] + checks + notes
