"""A life-size analytic head with fine detail, the study's stand-in for a cranial CT volume.

The dissertation's gold standard was a 512^3 cranial CT scan (0.5 mm voxels) that is not
available.  This phantom keeps what matters for a positioning-error study: a head-sized object
(so the field of view sees realistic edge density per area, unlike a head shrunk into a small
field of view), bone, soft tissue and air contrasts, and detail from 0.5 mm upwards -- and its
line integrals are exact (ellipsoids and finite elliptic cylinders, :mod:`phantoms.analytic`).

It is **not** the FORBILD head phantom (Lauritsch and Bruder), whose definition uses clipping
planes and overwriting densities that :mod:`phantoms.analytic` does not have; it borrows its
ideas -- a resolution insert of small bone cylinders of decreasing diameter, low-contrast
spheres, dense inner-ear-like bodies, and its tissue values -- on the Shepp-Logan head's
ellipsoids at 200 mm field of view (outer skull 138 x 184 x 162 mm).  Values are attenuation
relative to water, as a cranial CT volume holds them (CT number / 1000 + 1): skull 1.8, brain
1.045, ventricles (CSF) 1.0, the Shepp-Logan's inner ellipsoids 1.06-1.065 (FORBILD's values for
bone, brain and CSF; Toft's modified Shepp-Logan densities instead make bone 5x brain, which
over-weights bone edges against the head's mean value).  The detail sits within 30 mm of the
centre, inside the study's default 64 mm field of view:

* resolution insert: 7 cylinders along z (length 30 mm) of diameter 0.5, 0.6, 0.8, 1.0, 1.2,
  1.6, 2.0 mm at y = +20 mm, bone (1.8) in brain, the gaps equal to the diameters;
* low-contrast spheres of radius 1, 2, 3 and 4 mm at y = -14 mm, +0.01 (1 %, 10 HU);
* two dense bodies (semi-axes 4 x 2.5 x 3 mm, 1.645) at x = +-16 mm, y = -4 mm, turned by
  +-30 deg, like the petrous bone;
* an air cell (semi-axes 2.5 x 1.5 x 2 mm, 0: air) at (8, 8, 0) mm and a calcification
  (radius 0.75 mm, 1.545) at (0.5, -0.5, 0) mm, next to the isocentre, so that even a grid a few
  millimetres across sees detail.

Band-limit it like a scanner with the study's ``phantom_blur_mm`` (a Gaussian PSF: MTF
``exp(-2 pi^2 sigma^2 f^2)``).
"""

from __future__ import annotations

import numpy as np

from .analytic import Cylinder, Ellipsoid, EllipsoidPhantom
from .shepp_logan import shepp_logan_3d

__all__ = ["head_phantom_3d", "HEAD_FOV_MM", "INSERT_DIAMETERS_MM", "HEAD_SHEPP_LOGAN_DENSITIES"]

#: the Shepp-Logan frame of the head: outer skull 0.69, 0.92, 0.81 x 100 mm (semi-axes)
HEAD_FOV_MM = 200.0
#: additive values of the ten Shepp-Logan ellipsoids giving skull 1.8, brain 1.045, ventricles 1.0,
#: ellipsoid 5 1.06 and the small ones 1.065 (relative to water)
HEAD_SHEPP_LOGAN_DENSITIES = (1.8, -0.755, -0.045, -0.045, 0.015, 0.02, 0.02, 0.02, 0.02, 0.02)
#: values relative to water
BONE, BRAIN = 1.8, 1.045
#: diameters of the resolution insert's bone cylinders (mm)
INSERT_DIAMETERS_MM = (0.5, 0.6, 0.8, 1.0, 1.2, 1.6, 2.0)


def _detail() -> list:
    parts = []
    # resolution insert: neighbours one diameter apart, the row centred on x = 0
    widths = np.asarray(INSERT_DIAMETERS_MM)
    pitch = 2 * widths  # cylinder + gap
    x = np.cumsum(np.r_[0.0, 0.5 * (pitch[:-1] + pitch[1:])])
    x -= 0.5 * (x[0] + x[-1])
    for xc, d in zip(x, widths):
        parts.append(Cylinder((float(xc), 20.0, 0.0), (d / 2, d / 2, 15.0), density=BONE - BRAIN))
    for xc, radius in zip((-15.0, -6.0, 5.0, 17.0), (1.0, 2.0, 3.0, 4.0)):
        parts.append(Ellipsoid((xc, -14.0, 0.0), (radius,) * 3, density=0.01))
    for sign in (1.0, -1.0):
        parts.append(Ellipsoid((sign * 16.0, -4.0, 0.0), (4.0, 2.5, 3.0), rotation=(sign * np.pi / 6, 0.0, 0.0),
                               density=0.6))
    parts.append(Ellipsoid((8.0, 8.0, 0.0), (2.5, 1.5, 2.0), density=-BRAIN))
    parts.append(Ellipsoid((0.5, -0.5, 0.0), (0.75,) * 3, density=0.5))
    return parts


def head_phantom_3d(scale: float = 1.0, centre_mm=(0.0, 0.0, 0.0)) -> EllipsoidPhantom:
    """The detailed life-size head (module docstring); ``scale`` multiplies every length (1: an
    adult head, outer skull 138 x 184 x 162 mm), ``centre_mm`` moves it (mm)."""
    scale = float(scale)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale: expected a positive number, got {scale!r}")
    head = shepp_logan_3d(fov_mm=HEAD_FOV_MM).with_densities(HEAD_SHEPP_LOGAN_DENSITIES) + EllipsoidPhantom(_detail())
    if scale != 1.0:
        head = head.scaled(scale)
    return head.transformed(translation=np.asarray(centre_mm, dtype=np.float64)) if np.any(centre_mm) else head
