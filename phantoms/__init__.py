# robotic-cbct's 'phantoms' package (import cbct looks for this line to tell it from another distribution's 'phantoms')
"""Analytic and voxel phantoms: 3D Shepp-Logan, sine-wave MTF phantom, balls and cylinders.

* :class:`EllipsoidPhantom` -- an immutable set of :class:`Ellipsoid` and :class:`Cylinder`
  primitives (densities add where they overlap) with ``.voxelize(grid)`` (supersampled partial
  volume) and ``.line_integrals(geometry)`` (exact chords, Warp kernel on CPU or CUDA);
* :func:`shepp_logan_3d`, :func:`head_phantom_3d` (life-size, fine detail), :func:`ball`, :func:`cylinder` -- ready-made phantoms;
* :func:`sine_phantom` -- the chapter-5 sine-wave bar phantom for :func:`cbct.metrics.mtf`;
* :func:`marker_phantom` -- steel balls on a helix or two rings, for geometry calibration.
"""

from .analytic import Cylinder, Ellipsoid, EllipsoidPhantom, Phantom, ball, cylinder, euler_zxz
from .shepp_logan import (
    MODIFIED_SHEPP_LOGAN_DENSITIES,
    SHEPP_LOGAN_3D_TABLE,
    SHEPP_LOGAN_DENSITIES,
    shepp_logan_3d,
)
from .markers import PMMA_DENSITY_PER_MM, STEEL_DENSITY_PER_MM, MarkerPhantom, marker_phantom
from .head import head_phantom_3d
from .sine import DEFAULT_MTF_FREQUENCIES, SineLayout, SinePhantom, sine_phantom

from . import analytic, head, markers, shepp_logan, sine  # noqa: E402  (their __all__ lists, once)

# each module lists its public names once; the package exports them all
__all__ = [*analytic.__all__, *shepp_logan.__all__, *head.__all__, *sine.__all__, *markers.__all__]
