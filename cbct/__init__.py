"""Robotic cone-beam CT toolkit: arbitrary-pose projectors and FDK on Warp, with the metrics,
I/O and command line around them.

Every public name loads on first use (``import cbct`` and the foundation modules
``cbct.geometry``, ``cbct.device``, ``cbct.atomic`` load nothing of the CT layer; see
ARCHITECTURE.md for the layers).
"""

import os
import sys
import types

__version__ = "0.1.0"  # the package's only version string (pyproject.toml reads it from here)

# robotic-cbct installs five top-level packages; four of them have names that other distributions
# on the package index use too (kernels is common in GPU and ML environments).  Finding another
# distribution's module under one of those names would fail much later, deep inside a kernel
# launch, so it is refused here, in one line, before anything else loads.
_SIBLINGS = ("kernels", "phantoms", "robots", "planning")
_MARKER = "robotic-cbct"  # each sibling's __init__.py names the distribution in its first lines


def _check_siblings() -> None:
    from importlib.util import find_spec

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the folder holding cbct/
    fix = "install robotic-cbct into a virtual environment of its own (python -m venv ENV; ENV/bin/pip install ...)"
    for name in _SIBLINGS:
        try:
            spec = find_spec(name)
        except (ImportError, ValueError):
            spec = None
        origin = getattr(spec, "origin", None)
        if origin is None or not os.path.isfile(origin):
            raise ImportError(f"cbct: robotic-cbct's package '{name}' is missing from {here}; reinstall robotic-cbct")
        try:
            with open(origin, encoding="utf-8", errors="replace") as fh:
                head = fh.read(2000)
        except OSError:
            head = ""
        ours = os.path.dirname(os.path.dirname(os.path.abspath(origin))) == here and _MARKER in head
        if not ours:
            raise ImportError(f"cbct: 'import {name}' finds {origin}, a module of another distribution, not "
                              f"robotic-cbct's '{name}' package; {fix}")
    _check_no_other_distribution(here, fix)


def _check_no_other_distribution(site_dir: str, fix: str) -> None:
    """Another distribution installed into the same environment with one of our package names
    shares the folder (its files mixed with ours); its metadata says so."""
    try:
        entries = os.listdir(site_dir)
    except OSError:
        return
    if not any(e.startswith("robotic_cbct") and e.endswith((".dist-info", ".egg-info")) for e in entries):
        return  # not an installed copy (a source tree): nothing else was installed beside it
    names = set(_SIBLINGS) | {"cbct"}
    for entry in entries:
        if not entry.endswith((".dist-info", ".egg-info")) or entry.startswith("robotic_cbct"):
            continue
        meta = os.path.join(site_dir, entry)
        top = _read_lines(os.path.join(meta, "top_level.txt"))
        if top is None:  # wheels without top_level.txt list their files in RECORD
            record = _read_lines(os.path.join(meta, "RECORD")) or []
            top = {line.split("/", 1)[0] for line in record if "/" in line}
        clash = sorted(names & set(top))
        if clash:
            dist = entry.rsplit(".", 1)[0]
            raise ImportError(f"cbct: the distribution {dist} installed its own '{clash[0]}' package into "
                              f"{site_dir}, where robotic-cbct's is; {fix}")


def _read_lines(path: str):
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            return {line.strip() for line in fh if line.strip()}
    except OSError:
        return None


_check_siblings()

from .lazy import lazy_exports  # noqa: E402

# public name -> module that defines it (imported on first access, so `import cbct` stays light)
_LAZY = {
    "Geometry": "cbct.geometry",
    "VolumeGrid": "cbct.geometry",
    "circular_geometry": "cbct.geometry",
    "concatenate": "cbct.geometry",
    "rotation_matrix": "cbct.geometry",
    "resolve_device": "cbct.device",
    "forward_project": "cbct.reconstruct",
    "backproject": "cbct.projectors",
    "fdk": "cbct.reconstruct",
    "filter_projections": "cbct.fdk",
    "fdk_backproject": "cbct.fdk",
    "view_weights": "cbct.fdk",
    "parker_weights": "cbct.fdk",
    "trajectory_angles": "cbct.fdk",
    "load_config": "cbct.config",
    "ProgressBar": "cbct.progress",
    "StreamResult": "cbct.streaming",
    "fdk_streaming": "cbct.streaming",  # deprecated: cbct.fdk(..., memory=, out=)
    "forward_project_streaming": "cbct.streaming",  # deprecated: cbct.forward_project(..., memory=, out=)
    "Projector": "cbct.operator",
    "sirt": "cbct.iterative",
    "cgls": "cbct.iterative",
    "fista_tv": "cbct.iterative",
    "tv_denoise": "cbct.iterative",
    "transmission_noise": "cbct.noise",
    "expected_variance": "cbct.noise",
    "calibrate_from_markers": "cbct.marker_calibration",
    "detect_markers": "cbct.marker_calibration",
    "pose_errors": "cbct.marker_calibration",
    "refine_poses": "cbct.refine",
}

__all__ = [*_LAZY, "__version__"]
__getattr__, __dir__ = lazy_exports(__name__, _LAZY, ("__version__",))


class _Package(types.ModuleType):
    """The submodule ``cbct.fdk`` shares its name with the function ``cbct.fdk``: importing the
    submodule would rebind the package attribute to the module, so that binding is dropped and
    ``cbct.fdk`` stays the function (the module is ``sys.modules["cbct.fdk"]``)."""

    def __setattr__(self, name, value):
        if name == "fdk" and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
