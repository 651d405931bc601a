"""Robotic cone-beam CT toolkit: arbitrary-pose projectors and FDK on Warp, with the metrics,
I/O and command line around them.

Every public name loads on first use (``import cbct`` and the foundation modules
``cbct.geometry``, ``cbct.device``, ``cbct.atomic`` load nothing of the CT layer; see
ARCHITECTURE.md for the layers).
"""

import sys
import types

from .lazy import lazy_exports

__version__ = "0.1.0"

# public name -> module that defines it (imported on first access, so `import cbct` stays light)
_LAZY = {
    "Geometry": "cbct.geometry",
    "VolumeGrid": "cbct.geometry",
    "circular_geometry": "cbct.geometry",
    "concatenate": "cbct.geometry",
    "rotation_matrix": "cbct.geometry",
    "resolve_device": "cbct.device",
    "forward_project": "cbct.projectors",
    "backproject": "cbct.projectors",
    "fdk": "cbct.fdk",
    "filter_projections": "cbct.fdk",
    "fdk_backproject": "cbct.fdk",
    "view_weights": "cbct.fdk",
    "parker_weights": "cbct.fdk",
    "trajectory_angles": "cbct.fdk",
    "load_config": "cbct.config",
    "ProgressBar": "cbct.progress",
    "fdk_streaming": "cbct.streaming",
    "forward_project_streaming": "cbct.streaming",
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
