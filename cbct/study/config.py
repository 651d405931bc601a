"""Configuration of the positioning-error study: the error cases (Table 5-1 and user-defined),
the study's sizes and options (:class:`StudyConfig`), and the one loader of study TOML files
(:func:`load_study_config`).  Lengths in mm, angles in rad unless a name says ``_deg``/``_um``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field

import numpy as np

__all__ = ["StudyCase", "StudyConfig", "default_cases", "correction_cases", "load_study_config", "config_fingerprint", "METRIC_NAMES",
           "REFERENCE_SOURCE_TO_ISOCENTRE_MM", "REFERENCE_ISOCENTRE_TO_DETECTOR_MM", "REFERENCE_PIXEL_PITCH_MM",
           "REFERENCE_DETECTOR", "REFERENCE_SIZE", "REFERENCE_VIEWS", "REFERENCE_RAY_STEPS"]

# The reference scan of the dissertation (chapter 5 Methods).
REFERENCE_SOURCE_TO_ISOCENTRE_MM = 647.7
REFERENCE_ISOCENTRE_TO_DETECTOR_MM = 520.7
REFERENCE_PIXEL_PITCH_MM = (0.388, 0.776)
REFERENCE_DETECTOR = (374, 1014)  # (nv, nu): 374 rows of 1014 columns
REFERENCE_SIZE = 512
REFERENCE_VIEWS = 360
# Smallest study volume: the metrics correlate the centre slice inside the field of view, and a
# grid of fewer than 8 voxels a side leaves too few (size 1: a single voxel, r undefined).
MIN_SIZE = 8
REFERENCE_RAY_STEPS = 2048

METRIC_NAMES = ("r", "rms_eq53", "rms", "relative_error_percent")

#: the analytic phantoms a study can project (``StudyConfig.phantom``)
PHANTOMS = ("head", "shepp-logan")
#: default band limit of the head (Gaussian sigma, mm): MTF 0.5 at 0.37 lp/mm and 0.1 at 0.68 lp/mm,
#: the resolution of a clinical head CT reconstructed with a standard kernel on 0.5 mm pixels
HEAD_BLUR_MM = 0.5
#: slices of the default study's slab (16 mm at 0.5 mm): the centre-slice metrics and e over a
#: head-sized slab, at a quarter of a cube's detector rows (``full`` reconstructs the whole cube)
DEFAULT_SLICES = 32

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
    ``pivots`` says what the orientation error turns them about: ``"robots"`` (default) the
    points the robots turn them about -- the UTR's rotary-stage axis, 213.6 mm from the focal
    spot, and the PA-10's wrist centre, 170 mm behind the detector centre
    (:func:`robots.errors.end_effector_levers`); ``"self"`` the focal spot and the detector
    centre themselves.  A non-zero ``source_lever_mm`` / ``detector_lever_mm`` instead puts that
    pivot that far behind the focal spot / the detector face on the central ray
    (:func:`cbct.study.errors.error_levers`).
    ``kind="robot"``: robot-derived errors (:func:`cbct.study.errors.robot_derived_geometry`) with the
    options in ``robot`` (e.g. ``{"dh_residual_mm": 0.05, "encoder": True}``).
    ``correction``: how the reconstruction learns the actual poses (:mod:`cbct.pose_correction`):
    ``"none"`` (default: it uses the nominal ones), ``"markers"`` (a marker-phantom calibration
    scan along the same poses, :func:`cbct.calibrate_from_markers`) or ``"refine"``
    (marker-free, from the scan itself, :func:`cbct.refine_poses`).
    """

    number: int
    name: str
    kind: str = "uniform"
    position_mm: float = 0.0
    orientation_rad: float = 0.0
    robot: dict = field(default_factory=dict)
    source_lever_mm: float = 0.0
    detector_lever_mm: float = 0.0
    pivots: str = "robots"
    correction: str = "none"

    def __post_init__(self):
        from ..pose_correction import CORRECTIONS

        if self.correction not in CORRECTIONS:
            raise ValueError(f"case {self.number}: correction: expected one of {', '.join(CORRECTIONS)}, "
                             f"got {self.correction!r}")
        if self.pivots not in ("robots", "self"):
            raise ValueError(f"case {self.number}: pivots: expected 'robots' or 'self', got {self.pivots!r}")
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
        suffix = {"none": "", "markers": " + marker calibration", "refine": " + refinement"}[self.correction]
        return self._describe_errors() + suffix

    def _describe_errors(self) -> str:
        if self.kind == "robot":
            opts = ", ".join(f"{k}={v}" for k, v in sorted(self.robot.items()))
            return f"robot-derived errors ({opts})" if opts else "robot-derived errors"
        text = f"{self.position_mm * 1000:g} um, {math.degrees(self.orientation_rad):g} deg"
        if not self.orientation_rad:
            return text
        levers = [f"{name} lever {mm:g} mm" for name, mm in (("source", self.source_lever_mm), ("detector", self.detector_lever_mm)) if mm]
        if self.pivots == "self" and len(levers) < 2:
            levers.append("turned about themselves")
        return text + (f" ({', '.join(levers)})" if levers else "")


# cbct.study.errors.robot_derived_geometry options a case may set, and what each must be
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


def correction_cases() -> list[StudyCase]:
    """Case 6 corrected: 7 "6 + marker calibration" and 8 "6 + refinement" (the same errors as
    case 6 at every seed).  They are in the default case table but run only when named in
    ``cases`` (each costs a calibration scan or a refinement)."""
    six = {c.number: c for c in default_cases()}[6]
    return [dataclasses.replace(six, number=7, name="6 + marker calibration", correction="markers"),
            dataclasses.replace(six, number=8, name="6 + refinement", correction="refine")]


@dataclass(frozen=True)
class StudyConfig:
    """Everything a study run depends on (sizes in voxels/pixels, lengths in mm).

    ``detector`` is the detector's shape ``(nv, nu)`` (rows, columns), as everywhere in the API;
    ``None`` crops the reference pitch's detector to just cover the volume's field of view (plus
    ``detector_margin_px``).  ``cases`` lists case numbers to run from ``case_table``
    (default: Table 5-1's six; the table also holds :func:`correction_cases` 7 and 8, which run
    when named).  Seeds are ``seed, seed + 1, ...``.

    ``noise_i0`` (photons per pixel without attenuation) adds transmission noise
    (:func:`cbct.noise.transmission_noise`, with ``noise_electronic_sigma`` counts of Gaussian
    detector noise) to every case's projections, case 1 included, before FDK; the gold standard
    stays noise-free.  The phantom's densities are in arbitrary units (the modified Shepp-Logan
    skull is 1), so the noise is drawn on the line integrals times ``noise_density``, the
    attenuation in 1/mm of density 1 (default 0.02, ``cbct project --density``'s example), and
    divided back.  See :func:`study_noise`.  ``None`` (default): no noise, as before.
    """

    size: int = 128
    slices: int | None = DEFAULT_SLICES  # voxels along z (the rotation axis); None: size (a cube)
    voxel_size_mm: float = 0.5
    views: int = REFERENCE_VIEWS
    detector: tuple[int, int] | None = None  # (nv, nu): rows, columns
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
    phantom: str = "head"  # "head": phantoms.head_phantom_3d, life size; "shepp-logan": Toft's, filling the grid
    phantom_volume: str | None = None  # a head volume file standing in for the gold-standard scan
    # Gaussian sigma (mm) band-limiting the phantom like a scanner's PSF (MTF exp(-2 pi^2 sigma^2 f^2));
    # None: HEAD_BLUR_MM for the head, 0 (ideal step edges) otherwise
    phantom_blur_mm: float | None = None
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
        if self.slices is not None and not (_positive_int(self.slices) and self.slices >= MIN_SIZE):
            raise ValueError(f"slices: expected at least {MIN_SIZE} slices or none (a cube), got {self.slices!r}")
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
                raise ValueError(f"detector: expected two positive integers (nv, nu), got {self.detector!r}")
        if not (isinstance(self.pixel_pitch_mm, (tuple, list)) and len(self.pixel_pitch_mm) == 2
                and all(_positive_number(p) for p in self.pixel_pitch_mm)):
            raise ValueError(f"pixel_pitch_mm: expected two positive numbers (x, y) in mm, got {self.pixel_pitch_mm!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {self.seed!r}")
        if self.phantom not in PHANTOMS:
            raise ValueError(f"phantom: expected one of {', '.join(PHANTOMS)}, got {self.phantom!r}")
        if self.phantom == "head" and self.projector == "raymarch" and not self.phantom_volume:
            from phantoms import head_phantom_3d

            lo, hi = head_phantom_3d().bounds_mm
            span = np.array([self.size, self.size, self.slices or self.size]) * self.voxel_size_mm
            if np.any(hi - lo > span):
                raise ValueError(f"projector: the life-size head ({' x '.join(str(int(round(v))) for v in hi - lo)} mm) "
                                 f"does not fit the grid ({' x '.join(f'{v:g}' for v in span)} mm), so its voxels cannot "
                                 "be ray-marched whole; use the analytic projector (exact line integrals), a grid of "
                                 "at least 400 voxels of 0.5 mm a side, or phantom='shepp-logan'")
        if self.phantom_blur_mm is None:
            object.__setattr__(self, "phantom_blur_mm",
                               HEAD_BLUR_MM if self.phantom == "head" and not self.phantom_volume else 0.0)
        if not (isinstance(self.phantom_blur_mm, (int, float)) and not isinstance(self.phantom_blur_mm, bool)
                and math.isfinite(self.phantom_blur_mm) and self.phantom_blur_mm >= 0):
            raise ValueError(f"phantom_blur_mm: expected a non-negative number (Gaussian sigma in mm), "
                             f"got {self.phantom_blur_mm!r}")
        if self.ray_steps is not None and not _positive_int(self.ray_steps):
            raise ValueError(f"ray_steps: expected a positive integer, got {self.ray_steps!r}")
        if self.ray_steps is not None:
            from ..limits import max_ray_steps

            if self.ray_steps > max_ray_steps((self.size,)):
                raise ValueError(f"ray_steps: expected at most {max_ray_steps((self.size,))} steps per ray for size "
                                 f"{self.size} (cbct.limits.max_ray_steps), got {self.ray_steps}")
        if not isinstance(self.mtf, bool):
            raise ValueError(f"mtf: expected true or false, got {self.mtf!r}")
        if self.cutoff > 1:
            raise ValueError(f"cutoff: expected a fraction of the Nyquist frequency in (0, 1], got {self.cutoff!r}")
        from ..fdk import FILTERS, _canonical_filter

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
        table = self.case_table if self.case_table is not None else tuple(default_cases() + correction_cases())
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
        base = dict(size=REFERENCE_SIZE, slices=None, views=REFERENCE_VIEWS, detector=REFERENCE_DETECTOR,
                    ray_steps=REFERENCE_RAY_STEPS)
        base.update(overrides)
        return cls(**base)

    def selected_cases(self) -> list[StudyCase]:
        if self.cases is None:  # every case but the built-in correction cases, which run when named
            builtin = correction_cases()
            return [c for c in self.case_table if c not in builtin]
        by_number = {c.number: c for c in self.case_table}
        return [by_number[n] for n in self.cases]

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["case_table"] = [dataclasses.asdict(c) for c in self.case_table]
        return d


# -- configuration files ------------------------------------------------------------------------

_CONFIG_KEYS = {f.name for f in dataclasses.fields(StudyConfig)} - {"case_table"}


def load_study_config(path: str, **overrides) -> StudyConfig:
    """Read a study TOML file: a ``[study]`` table of :class:`StudyConfig` fields and optional
    ``[[case]]`` tables (``number``, ``name``, ``kind``, ``position_um`` or ``position_mm``,
    ``orientation_deg``, and for ``kind = "robot"`` any :func:`cbct.study.errors.robot_derived_geometry`
    options).  Cases given in the file are added to Table 5-1's (same number replaces).
    ``overrides`` (e.g. from the command line) win over the file.

    One key differs from its field: ``detector = [nu, nv]`` takes columns first (as the command
    line's ``--detector NU NV`` does, and as it always has), and becomes the field's ``(nv, nu)``.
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
    if "detector" in study:
        columns_rows = study["detector"]
        if not (isinstance(columns_rows, tuple) and len(columns_rows) == 2 and all(_positive_int(n) for n in columns_rows)):
            raise ValueError(f"{path}: [study] detector: expected [nu, nv], two positive integers (columns first), "
                             f"got {columns_rows!r}")
        study["detector"] = columns_rows[::-1]
    table = {c.number: c for c in default_cases() + correction_cases()}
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
    correction = {"correction": entry.pop("correction")} if "correction" in entry else {}
    if kind == "uniform":
        if "position_um" in entry and "position_mm" in entry:
            raise ValueError(f"{where}: give position_um or position_mm, not both")
        position = float(entry.pop("position_um")) / 1000.0 if "position_um" in entry else float(entry.pop("position_mm", 0.0))
        orientation = math.radians(float(entry.pop("orientation_deg", 0.0)))
        levers = {key: float(entry.pop(key)) for key in ("source_lever_mm", "detector_lever_mm") if key in entry}
        if "pivots" in entry:
            levers["pivots"] = entry.pop("pivots")
        if entry:
            raise ValueError(f"{where}: unknown key {sorted(entry)[0]!r} for a uniform case (expected number, name, "
                             "kind, position_um/position_mm, orientation_deg, pivots, source_lever_mm, detector_lever_mm, "
                             "correction)")
        return StudyCase(number, name, "uniform", position, orientation, **levers, **correction)
    if kind == "robot":
        return StudyCase(number, name, "robot", robot=entry, **correction)
    raise ValueError(f"{where}: kind: expected 'uniform' or 'robot', got {kind!r}")




# the noise options, left out of a noise-free run's fingerprint (so runs from before they existed resume)
NOISE_KEYS = ("noise_i0", "noise_electronic_sigma", "noise_density")


def config_fingerprint(config: StudyConfig) -> str:
    """A short hash of everything a result depends on; ``partial/`` files carry it, and
    ``resume`` reuses only those whose fingerprint matches."""
    d = config.to_dict()
    if d["detector"] is not None:  # fingerprinted columns first, as before the field became (nv, nu)
        d["detector"] = d["detector"][::-1]
    # the correction cases and the correction field leave the fingerprints of runs without them
    # as they were before (so those runs resume)
    selected = {c.number for c in config.selected_cases()}
    builtin = [dataclasses.asdict(c) for c in correction_cases()]
    d["case_table"] = [{k: v for k, v in c.items() if not (k == "correction" and v == "none")}
                       for c in d["case_table"] if not (c in builtin and c["number"] not in selected)]
    if config.noise_i0 is None:
        for key in NOISE_KEYS:
            d.pop(key)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]
