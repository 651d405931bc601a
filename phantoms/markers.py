"""Marker (calibration) phantoms: steel balls at known positions in a weak plastic holder.

A calibration scan of such a phantom lets each view's actual geometry be measured from the
images (:func:`cbct.calibrate_from_markers`): the balls' centres are known in the phantom's
frame, their shadows are found in each projection, and each view's projection matrix follows.

:func:`marker_phantom` lays the balls on a helix (every ball at its own height, so one ball's
shadow meets another's only where the helix's front and back cross) or on two rings (the
layout of many commercial phantoms; front and back balls of a ring can shadow each other).
The phantom's line integrals are exact (ball chords, :class:`phantoms.EllipsoidPhantom`).

Units: mm; densities in attenuation per mm (stainless steel at about 80 keV: about 0.3/mm;
PMMA about 0.02/mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .analytic import Cylinder, Ellipsoid, EllipsoidPhantom

__all__ = ["MarkerPhantom", "marker_phantom", "STEEL_DENSITY_PER_MM", "PMMA_DENSITY_PER_MM"]

#: linear attenuation of stainless steel (about 7.9 g/cm^3) near 80 keV effective energy, 1/mm
STEEL_DENSITY_PER_MM = 0.3
#: linear attenuation of PMMA near 80 keV effective energy, 1/mm
PMMA_DENSITY_PER_MM = 0.02


@dataclass(frozen=True, eq=False)
class MarkerPhantom:
    """Balls at known positions, optionally in a uniform cylindrical holder.

    Attributes
    ----------
    centres_mm : (n_balls, 3) world positions of the ball centres (mm).
    radii_mm : (n_balls,) ball radii (mm).
    densities : (n_balls,) attenuation of each ball (1/mm), *above* the holder's where the
        holder contains the ball (densities add, as for every analytic phantom).
    holder : None, or ``(radius_mm, height_mm, density)`` of a solid cylinder about +z
        centred on the origin.
    """

    centres_mm: np.ndarray
    radii_mm: np.ndarray
    densities: np.ndarray
    holder: tuple | None = None

    def __post_init__(self):
        c = np.array(self.centres_mm, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 6 or not np.all(np.isfinite(c)):
            raise ValueError(f"centres_mm: expected (n_balls, 3) finite positions with n_balls >= 6, got shape {c.shape}")
        n = c.shape[0]
        r = np.broadcast_to(np.asarray(self.radii_mm, dtype=np.float64), (n,)).copy()
        if not np.all(np.isfinite(r) & (r > 0)):
            raise ValueError("radii_mm: expected positive ball radii (mm)")
        d = np.broadcast_to(np.asarray(self.densities, dtype=np.float64), (n,)).copy()
        if not np.all(np.isfinite(d) & (d > 0)):
            raise ValueError("densities: expected positive ball attenuations (1/mm)")
        gap = np.linalg.norm(c[:, None] - c[None], axis=2) - r[:, None] - r[None]
        np.fill_diagonal(gap, np.inf)
        if np.any(gap < 0):
            i, j = np.unravel_index(int(np.argmin(gap)), gap.shape)
            raise ValueError(f"centres_mm: balls {i} and {j} intersect")
        if self.holder is not None:
            try:
                hr, hh, hd = (float(x) for x in self.holder)
            except (TypeError, ValueError):
                raise ValueError(f"holder: expected (radius_mm, height_mm, density), got {self.holder!r}") from None
            if not (hr > 0 and hh > 0 and hd >= 0 and np.isfinite(hr + hh + hd)):
                raise ValueError(f"holder: expected positive radius and height (mm) and a density >= 0, got {self.holder!r}")
            object.__setattr__(self, "holder", (hr, hh, hd))
        for name, arr in (("centres_mm", c), ("radii_mm", r), ("densities", d)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_balls(self) -> int:
        return self.centres_mm.shape[0]

    @property
    def phantom(self) -> EllipsoidPhantom:
        """The balls (and holder) as an :class:`EllipsoidPhantom` (exact line integrals)."""
        prims = [Ellipsoid(tuple(c), (r, r, r), None, d) for c, r, d in zip(self.centres_mm, self.radii_mm, self.densities)]
        if self.holder is not None and self.holder[2] > 0:
            hr, hh, hd = self.holder
            prims.append(Cylinder((0.0, 0.0, 0.0), (hr, hr, 0.5 * hh), None, hd))
        return EllipsoidPhantom(prims)

    def line_integrals(self, geometry, *, device=None, progress=None) -> np.ndarray:
        """Exact line integrals ``(n_views, nv, nu)`` float32 (attenuation x mm) for ``geometry``."""
        return self.phantom.line_integrals(geometry, device=device, progress=progress)

    def transformed(self, rotation=None, translation=None) -> "MarkerPhantom":
        """The phantom moved by ``x -> R x + t`` (a holder must stay about +z through the origin,
        so only phantoms without a holder may move)."""
        from cbct.geometry import rigid_motion

        R, t = rigid_motion(rotation, translation)
        if self.holder is not None and not (np.allclose(R[:, 2], [0, 0, 1]) and np.allclose(t, 0)):
            raise ValueError("transformed: a phantom with a holder can only turn about +z")
        return MarkerPhantom(self.centres_mm @ R.T + t, self.radii_mm, self.densities, self.holder)


def marker_phantom(
    layout: str = "helix",
    *,
    n_balls: int = 24,
    radius_mm: float = 40.0,
    height_mm: float = 60.0,
    ball_diameter_mm: float = 2.0,
    density: float = STEEL_DENSITY_PER_MM,
    turns: float = 1.0,
    holder_density: float = 0.0,
) -> MarkerPhantom:
    """A marker phantom about the isocentre, balls on a cylinder of ``radius_mm`` about +z.

    Parameters
    ----------
    layout : ``"helix"`` -- ball ``k`` at angle ``2 pi turns k / n_balls`` and height
        ``-height/2 + height k / (n_balls - 1)``; or ``"rings"`` -- two rings of
        ``n_balls / 2`` at ``z = -height/2`` and ``+height/2``, the upper ring turned by half
        a ball spacing (so the two rings' shadows never coincide).
    n_balls : number of balls (>= 6; even for rings).
    radius_mm, height_mm : the cylinder the balls sit on (mm).
    ball_diameter_mm : ball diameter (mm).
    density : the balls' attenuation (1/mm; default stainless steel, 0.3/mm).
    turns : helix turns over the height (ignored for rings: refused if not 1).
    holder_density : attenuation (1/mm) of a solid plastic cylinder holding the balls
        (radius ``radius_mm + ball_diameter_mm``, height ``height_mm + 2 ball_diameter_mm``);
        0 (default) for none.  Ball densities are set so steel reads ``density`` inside it.
    """
    if layout not in ("helix", "rings"):
        raise ValueError(f"layout: expected 'helix' or 'rings', got {layout!r}")
    if isinstance(n_balls, bool) or not isinstance(n_balls, (int, np.integer)) or n_balls < 6:
        raise ValueError(f"n_balls: expected an integer >= 6, got {n_balls!r}")
    for name, value in (("radius_mm", radius_mm), ("height_mm", height_mm), ("ball_diameter_mm", ball_diameter_mm),
                        ("density", density), ("turns", turns)):
        if isinstance(value, bool) or not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive number, got {value!r}")
    if not (np.isfinite(holder_density) and 0 <= holder_density < density):
        raise ValueError(f"holder_density: expected a number from 0 to below density ({density}), got {holder_density!r}")
    n = int(n_balls)
    if layout == "helix":
        k = np.arange(n)
        angle = 2 * np.pi * turns * k / n
        z = -0.5 * height_mm + height_mm * k / (n - 1)
    else:
        if n % 2:
            raise ValueError(f"n_balls: two rings need an even number of balls, got {n}")
        if turns != 1.0:
            raise ValueError("turns: only used by the helix layout")
        m = n // 2
        k = np.arange(m)
        angle = np.concatenate([2 * np.pi * k / m, 2 * np.pi * (k + 0.5) / m])
        z = np.concatenate([np.full(m, -0.5 * height_mm), np.full(m, 0.5 * height_mm)])
    centres = np.stack([radius_mm * np.cos(angle), radius_mm * np.sin(angle), z], axis=1)
    holder = None
    if holder_density > 0:
        holder = (radius_mm + ball_diameter_mm, height_mm + 2 * ball_diameter_mm, holder_density)
    return MarkerPhantom(centres, 0.5 * ball_diameter_mm, density - holder_density, holder)
