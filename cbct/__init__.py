"""Robotic cone-beam CT toolkit: arbitrary-pose projectors and FDK on Warp, with the metrics,
I/O and command line around them.

Geometry types are plain numpy and load at once; the Warp-backed operators load on first use.
"""

from importlib import import_module

from .geometry import Geometry, VolumeGrid, circular_geometry, concatenate, rotation_matrix

__version__ = "0.1.0"

# public name -> module that defines it (imported on first access, so `import cbct` stays light)
_LAZY = {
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
}

# The submodule cbct.fdk shares its name with the function: import the function now, so that
# `cbct.fdk` stays the function even after something imports the submodule (cheap: numpy only,
# Warp loads on first use).
from .fdk import fdk  # noqa: E402

__all__ = ["Geometry", "VolumeGrid", "circular_geometry", "concatenate", "rotation_matrix", "__version__", *_LAZY]


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'cbct' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value
