"""The positioning-error sensitivity study of the dissertation's chapter 5, reproduced and extended.

For each error case (Table 5-1, plus user-defined and robot-derived cases) and each seed:

1. perturb the nominal circular scan's poses where the robots make the error (the *actual*
   geometry the projector sees; :mod:`cbct.study.errors`, :mod:`robots.errors`),
2. project the phantom with the actual poses -- exact analytic line integrals by default,
   or voxel ray-marching,
3. reconstruct by FDK with the *nominal* poses,
4. compare with the error-free reconstruction (the dissertation's gold standard ``f0``: case 1
   has RMSe 0 and r 1) and with the phantom itself: correlation r on the centre slice (eq. 5.2),
   RMS error (eq. 5.3 and the conventional one), relative error (%), line profiles, and the MTF
   (eq. 5.1) on the sine-wave phantom, normalised by the phantom's own MTF.

The rooms, each a module found by its name:

* :mod:`cbct.study.config` -- the cases and :class:`StudyConfig`, the one loader of study TOML
  files (:func:`load_study_config`), the fingerprint that ``partial/`` files carry;
* :mod:`cbct.study.scan` -- the nominal scan, the sine phantom's MTF scan, the phantom;
* :mod:`cbct.study.errors` -- each case's actual geometry and the MTF its errors predict;
* :mod:`cbct.study.noise` -- photon noise shared by every case at a seed;
* :mod:`cbct.study.run` -- the run loop with resume (:func:`run_study`);
* :mod:`cbct.study.results` -- summaries over seeds, ``results.json`` and ``results.csv``;
* :mod:`cbct.study.figures` -- the PNG figures (on ``matplotlib.figure.Figure``);
* :mod:`cbct.study.report` -- ``report.md`` and the paired ordering tests.

Everything is written under ``out/``: ``results.json``, ``results.csv``, ``report.md``, the
figures, and ``partial/`` (one file per finished case x seed, used by ``resume=True``).
The names that ``cbct.study`` had as one module are importable from here as before.
"""

from .config import (DEFAULT_NOISE_DENSITY, MAX_NOISE_I0, METRIC_NAMES, MIN_SIZE, REFERENCE_DETECTOR,
                     REFERENCE_ISOCENTRE_TO_DETECTOR_MM, REFERENCE_PIXEL_PITCH_MM, REFERENCE_RAY_STEPS,
                     REFERENCE_SIZE, REFERENCE_SOURCE_TO_ISOCENTRE_MM, REFERENCE_VIEWS, StudyCase, StudyConfig,
                     config_fingerprint, default_cases, load_study_config)
from .errors import actual_geometry, predicted_jitter_mtf
from .noise import noise_seed, study_noise
from .report import TABLE_5_2, ordering_verdict, report_markdown
from . import run as run_module
from .run import StudyScan, run_study, study_tasks
from .scan import check_memory, detector_covering, memory_estimate, mtf_scan, nominal_scan, study_phantom

#: the old name of :func:`load_study_config` (one loader, two names; kept for one release)
load_config = load_study_config
#: old private names, still used by callers written against the one-module ``cbct.study``
_phantom = study_phantom
_fingerprint = config_fingerprint
_load_npz = run_module._load_npz
_save_npz = run_module._save_npz

__all__ = ["StudyCase", "StudyConfig", "default_cases", "load_study_config", "load_config", "run_study",
           "study_noise", "noise_seed", "METRIC_NAMES", "actual_geometry", "nominal_scan", "predicted_jitter_mtf",
           "ordering_verdict", "report_markdown", "detector_covering", "TABLE_5_2", "StudyScan", "study_tasks",
           "config_fingerprint", "check_memory", "memory_estimate", "mtf_scan", "study_phantom", "DEFAULT_NOISE_DENSITY",
           "MAX_NOISE_I0", "MIN_SIZE", "REFERENCE_DETECTOR", "REFERENCE_ISOCENTRE_TO_DETECTOR_MM",
           "REFERENCE_PIXEL_PITCH_MM", "REFERENCE_RAY_STEPS", "REFERENCE_SIZE", "REFERENCE_SOURCE_TO_ISOCENTRE_MM",
           "REFERENCE_VIEWS"]
