"""Analytic phantoms made of ellipsoids and finite elliptic cylinders.

A phantom is an immutable set of primitives; densities *add* where primitives overlap (as in
the Shepp-Logan phantom).  It can be

* voxelised onto any :class:`cbct.VolumeGrid` (the mean density over each voxel box, by
  supersampling the voxels that a boundary passes through), and
* projected exactly: line integrals are sums of density x chord length, from closed-form
  ray-ellipsoid and ray-cylinder intersections, for any :class:`cbct.Geometry`.

Units: mm for positions and lengths, rad for angles; densities are in whatever attenuation
units the caller chooses (line integrals are density x mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np

from cbct.geometry import Geometry, VolumeGrid, rigid_motion

from ._launch import project_views, voxelize_slabs

__all__ = [
    "Ellipsoid",
    "Cylinder",
    "EllipsoidPhantom",
    "Phantom",
    "euler_zxz",
    "ball",
    "cylinder",
]

KIND_ELLIPSOID = 0
KIND_CYLINDER = 1


def euler_zxz(phi_rad: float, theta_rad: float, psi_rad: float) -> np.ndarray:
    """Rotation matrix (local -> world) for z-x-z Euler angles, as in Schabel's ``phantom3d``.

    ``phantom3d`` maps world coordinates into an ellipsoid's frame with Goldstein's passive
    matrix ``A(phi, theta, psi)`` (``phi`` about z, then ``theta`` about the new x, then ``psi``
    about the new z).  This returns ``A^T = Rz(phi) Rx(theta) Rz(psi)`` (active rotations), the
    matrix whose columns are the ellipsoid's semi-axis directions in the world.
    """
    cphi, sphi = np.cos(phi_rad), np.sin(phi_rad)
    cth, sth = np.cos(theta_rad), np.sin(theta_rad)
    cpsi, spsi = np.cos(psi_rad), np.sin(psi_rad)
    a = np.array(
        [
            [cpsi * cphi - cth * sphi * spsi, cpsi * sphi + cth * cphi * spsi, spsi * sth],
            [-spsi * cphi - cth * sphi * cpsi, -spsi * sphi + cth * cphi * cpsi, cpsi * sth],
            [sth * sphi, -sth * cphi, cth],
        ]
    )
    return a.T


def _rotation(name: str, value) -> np.ndarray:
    if value is None:
        r = np.eye(3)
    else:
        r = np.asarray(value, dtype=np.float64)
        if r.shape == (3,):
            if not np.all(np.isfinite(r)):
                raise ValueError(f"{name}: Euler angles must be finite, got {value!r}")
            r = euler_zxz(*r)
        elif r.shape != (3, 3):
            raise ValueError(f"{name}: expected a 3x3 rotation matrix or 3 z-x-z Euler angles (rad), got shape {r.shape}")
        if not np.all(np.isfinite(r)) or not np.allclose(r @ r.T, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
            raise ValueError(f"{name}: not a proper rotation matrix (R R^T = I, det R = +1)")
    r = np.array(r, dtype=np.float64)
    r.setflags(write=False)
    return r


def _vector3(name: str, value, positive: bool = False) -> tuple[float, float, float]:
    arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    if arr.shape == (1,) and positive:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected 3 finite numbers, got {value!r}")
    if positive and not np.all(arr > 0):
        raise ValueError(f"{name}: expected positive lengths (mm), got {value!r}")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True, eq=False)
class _Primitive:
    centre_mm: tuple
    semi_axes_mm: tuple
    rotation: np.ndarray | Sequence | None = None
    density: float = 1.0

    kind = -1

    def __post_init__(self):
        object.__setattr__(self, "centre_mm", _vector3(f"{type(self).__name__}.centre_mm", self.centre_mm))
        object.__setattr__(
            self, "semi_axes_mm", _vector3(f"{type(self).__name__}.semi_axes_mm", self.semi_axes_mm, positive=True)
        )
        object.__setattr__(self, "rotation", _rotation(f"{type(self).__name__}.rotation", self.rotation))
        # (the number check cbct.interop._float makes too, kept here: the message names the field)
        try:
            density = float(self.density)
        except (TypeError, ValueError):
            raise ValueError(f"{type(self).__name__}.density: expected a number, got {self.density!r}") from None
        if not np.isfinite(density):
            raise ValueError(f"{type(self).__name__}.density: expected a finite number, got {self.density!r}")
        object.__setattr__(self, "density", density)

    @property
    def to_local(self) -> np.ndarray:
        """3x3 matrix mapping a world offset from the centre to local unit-shape coordinates."""
        return np.diag(1.0 / np.asarray(self.semi_axes_mm)) @ self.rotation.T

    def contains(self, points_mm) -> np.ndarray:
        """Boolean array ``(...)``: which world points ``(..., 3)`` (mm) lie inside."""
        q = (np.asarray(points_mm, dtype=np.float64) - np.asarray(self.centre_mm)) @ self.to_local.T
        return self._inside_local(q)

    def _replace(self, **changes):
        values = dict(
            centre_mm=self.centre_mm, semi_axes_mm=self.semi_axes_mm, rotation=self.rotation, density=self.density
        )
        values.update(changes)
        return type(self)(**values)

    def scaled(self, factor: float):
        """The primitive scaled by ``factor`` about the world origin (density unchanged)."""
        f = float(factor)
        return self._replace(
            centre_mm=tuple(f * c for c in self.centre_mm), semi_axes_mm=tuple(f * a for a in self.semi_axes_mm)
        )

    def transformed(self, rotation: np.ndarray, translation: np.ndarray):
        """The primitive moved by ``x -> R x + t`` (R proper rotation, t in mm)."""
        return self._replace(centre_mm=tuple(rotation @ np.asarray(self.centre_mm) + translation), rotation=rotation @ self.rotation)

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return (
            self.centre_mm == other.centre_mm
            and self.semi_axes_mm == other.semi_axes_mm
            and np.array_equal(self.rotation, other.rotation)
            and self.density == other.density
        )

    __hash__ = None


class Ellipsoid(_Primitive):
    """A solid ellipsoid of uniform density.

    Parameters
    ----------
    centre_mm : (x, y, z) world position of the centre (mm).
    semi_axes_mm : (a, b, c) semi-axis lengths along the ellipsoid's own x, y, z axes (mm).
    rotation : None (axes along the world axes), a 3x3 rotation matrix whose columns are the
        ellipsoid's axes in world coordinates (local -> world), or three z-x-z Euler angles
        ``(phi, theta, psi)`` in rad with the convention of :func:`euler_zxz`.
    density : added to every point inside (attenuation units, e.g. 1/mm).
    """

    kind = KIND_ELLIPSOID

    @staticmethod
    def _inside_local(q):
        return np.einsum("...i,...i->...", q, q) <= 1.0

    @property
    def volume_mm3(self) -> float:
        a, b, c = self.semi_axes_mm
        return 4.0 / 3.0 * np.pi * a * b * c


class Cylinder(_Primitive):
    """A solid finite elliptic cylinder of uniform density (axis along its local z).

    Parameters
    ----------
    centre_mm : (x, y, z) world position of the centre of the axis (mm).
    semi_axes_mm : (a, b, h) -- cross-section semi-axes along local x and y, and *half* the
        height along local z (mm).  A circular cylinder of radius r and height H is (r, r, H/2).
    rotation : as for :class:`Ellipsoid`; the third column is the cylinder's axis.
    density : added to every point inside.

    :func:`cylinder` builds a circular one from a radius, height and axis direction.
    """

    kind = KIND_CYLINDER

    @staticmethod
    def _inside_local(q):
        return (q[..., 0] ** 2 + q[..., 1] ** 2 <= 1.0) & (np.abs(q[..., 2]) <= 1.0)

    @property
    def volume_mm3(self) -> float:
        a, b, h = self.semi_axes_mm
        return np.pi * a * b * 2.0 * h


class EllipsoidPhantom:
    """An immutable set of :class:`Ellipsoid` and :class:`Cylinder` primitives.

    Densities add where primitives overlap.  ``phantom.primitives`` is the tuple of primitives;
    the phantom is iterable and has a length.
    """

    __slots__ = ("_primitives",)

    def __init__(self, primitives: Iterable[_Primitive]):
        prims = tuple(primitives)
        if not prims:
            raise ValueError("primitives: expected at least one Ellipsoid or Cylinder")
        for k, p in enumerate(prims):
            if not isinstance(p, _Primitive) or p.kind < 0:
                raise ValueError(f"primitives[{k}]: expected an Ellipsoid or Cylinder, got {type(p).__name__}")
        object.__setattr__(self, "_primitives", prims)

    def __setattr__(self, name, value):
        raise AttributeError("EllipsoidPhantom is immutable")

    @property
    def primitives(self) -> tuple:
        return self._primitives

    def __len__(self) -> int:
        return len(self._primitives)

    def __iter__(self):
        return iter(self._primitives)

    def __getitem__(self, index):
        return self._primitives[index]

    def __add__(self, other: "EllipsoidPhantom") -> "EllipsoidPhantom":
        """The union of two phantoms' primitives (densities add)."""
        if not isinstance(other, EllipsoidPhantom):
            return NotImplemented
        return EllipsoidPhantom(self._primitives + other._primitives)

    def __eq__(self, other):
        if not isinstance(other, EllipsoidPhantom):
            return NotImplemented
        return self._primitives == other._primitives

    __hash__ = None

    def __repr__(self) -> str:
        n_e = sum(p.kind == KIND_ELLIPSOID for p in self._primitives)
        return f"EllipsoidPhantom({n_e} ellipsoid(s), {len(self) - n_e} cylinder(s))"

    # -- geometry --------------------------------------------------------------------------------
    def scaled(self, factor: float) -> "EllipsoidPhantom":
        """The phantom scaled by ``factor`` (> 0) about the world origin; densities unchanged,
        so line integrals scale by ``factor``."""
        try:
            f = float(factor)
        except (TypeError, ValueError):
            raise ValueError(f"factor: expected a positive number, got {factor!r}") from None
        if not (np.isfinite(f) and f > 0):
            raise ValueError(f"factor: expected a positive finite number, got {factor!r}")
        return EllipsoidPhantom(p.scaled(f) for p in self._primitives)

    def transformed(self, rotation=None, translation=None) -> "EllipsoidPhantom":
        """The phantom moved rigidly by ``x -> R x + t``.

        ``rotation``: 3x3 proper rotation (or a 4x4 homogeneous transform, with ``translation``
        omitted); ``translation``: (3,) in mm.
        """
        R, t = rigid_motion(rotation, translation)
        return EllipsoidPhantom(p.transformed(R, t) for p in self._primitives)

    def with_densities(self, densities: Sequence[float]) -> "EllipsoidPhantom":
        """A copy with each primitive's density replaced (one value per primitive)."""
        d = np.asarray(densities, dtype=np.float64)
        if d.shape != (len(self),):
            raise ValueError(f"densities: expected {len(self)} values, got shape {d.shape}")
        return EllipsoidPhantom(p._replace(density=float(x)) for p, x in zip(self._primitives, d))

    @property
    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box (min, max), each (x, y, z) in mm, that contains every primitive."""
        lo, hi = [], []
        for p in self._primitives:
            # half-extent of the local box [-1, 1]^3 scaled and rotated: sum |R_ij| a_j
            half = np.abs(p.rotation) @ np.asarray(p.semi_axes_mm)
            if p.kind == KIND_ELLIPSOID:
                # ellipsoid support function along each world axis: sqrt(sum (R_ij a_j)^2)
                half = np.sqrt(((p.rotation * np.asarray(p.semi_axes_mm)) ** 2).sum(axis=1))
            lo.append(np.asarray(p.centre_mm) - half)
            hi.append(np.asarray(p.centre_mm) + half)
        return np.min(lo, axis=0), np.max(hi, axis=0)

    # -- evaluation ----------------------------------------------------------------------------
    def density_at(self, points_mm) -> np.ndarray:
        """Density at world points ``(..., 3)`` (mm), float64 ``(...)`` -- numpy, no supersampling."""
        pts = np.asarray(points_mm, dtype=np.float64)
        if pts.shape[-1:] != (3,):
            raise ValueError(f"points_mm: expected shape (..., 3), got {pts.shape}")
        total = np.zeros(pts.shape[:-1])
        for p in self._primitives:  # loop over primitives (few), vectorised over points
            total += p.density * p.contains(pts)
        return total

    def _arrays(self):
        centres = np.array([p.centre_mm for p in self._primitives], dtype=np.float32)
        to_local = np.array([p.to_local for p in self._primitives], dtype=np.float32)
        densities = np.array([p.density for p in self._primitives], dtype=np.float32)
        kinds = np.array([p.kind for p in self._primitives], dtype=np.int32)
        # largest stretch of the world->local map: 1 / smallest semi-axis
        stretch = np.array([1.0 / min(p.semi_axes_mm) for p in self._primitives], dtype=np.float64)
        return centres, to_local, densities, kinds, stretch

    def voxelize(self, grid: VolumeGrid, *, supersample: int = 3, device=None) -> np.ndarray:
        """Mean density over each voxel of ``grid``, ``(nz, ny, nx)`` float32.

        Voxels that a primitive's boundary may cross are sampled at ``supersample^3`` points
        (midpoint rule over the voxel box) so edges get partial-volume values; the others take
        the exact value at once.  ``supersample=1`` samples voxel centres only.

        Parameters
        ----------
        grid : the volume grid (mm).
        supersample : samples per axis in boundary voxels, 1 to 16.
        device : None (CUDA if present, else CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        """
        from kernels import phantom_kernels as pk

        if not isinstance(grid, VolumeGrid):
            raise ValueError(f"grid: expected a cbct.VolumeGrid, got {type(grid).__name__}")
        if isinstance(supersample, bool) or not isinstance(supersample, (int, np.integer)) or not 1 <= supersample <= 16:
            raise ValueError(f"supersample: expected an integer from 1 to 16, got {supersample!r}")
        centres, to_local, densities, kinds, stretch = self._arrays()
        half_diagonal = 0.5 * float(np.linalg.norm(grid.voxel_size_mm))
        # a little slack so float32 rounding never misclassifies a voxel as wholly in or out
        radii = (half_diagonal * stretch * (1.0 + 1e-4) + 1e-5).astype(np.float32)

        def inputs(dev):
            import warp as wp

            return [
                int(supersample),
                wp.array(centres, dtype=wp.vec3, device=dev),
                wp.array(to_local, dtype=wp.mat33, device=dev),
                wp.array(densities, dtype=wp.float32, device=dev),
                wp.array(kinds, dtype=wp.int32, device=dev),
                wp.array(radii, dtype=wp.float32, device=dev),
            ]

        return voxelize_slabs(grid, pk.voxelize_primitives, inputs, device=device)

    def line_integrals(
        self,
        geometry: Geometry,
        *,
        device=None,
        progress: Callable[[int, int], None] | None = None,
    ) -> np.ndarray:
        """Exact line integrals ``(n_views, nv, nu)`` float32 (density x mm).

        Each ray runs from the view's source to a pixel centre exactly as
        :class:`cbct.Geometry` defines pixels; the value is the sum over primitives of density
        times the length of the ray segment inside it (closed-form chords, no sampling).  Only
        the segment between source and pixel counts.

        Parameters
        ----------
        geometry : the views (mm).
        device : None (CUDA if present, else CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        progress : optional ``progress(views_done, n_views)``, called after each batch.
        """
        from kernels import phantom_kernels as pk

        centres, to_local, densities, kinds, _ = self._arrays()

        def inputs(dev):
            import warp as wp

            return [
                wp.array(centres, dtype=wp.vec3, device=dev),
                wp.array(to_local, dtype=wp.mat33, device=dev),
                wp.array(densities, dtype=wp.float32, device=dev),
                wp.array(kinds, dtype=wp.int32, device=dev),
            ]

        return project_views(geometry, pk.primitive_line_integrals, inputs, device=device, progress=progress)


Phantom = EllipsoidPhantom


def ball(radius_mm: float, density: float = 1.0, centre_mm=(0.0, 0.0, 0.0)) -> EllipsoidPhantom:
    """A uniform ball of ``radius_mm`` (mm) centred at ``centre_mm``."""
    r = float(radius_mm)
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"radius_mm: expected a positive number, got {radius_mm!r}")
    return EllipsoidPhantom([Ellipsoid(centre_mm, (r, r, r), None, density)])


def _axis_rotation(axis) -> np.ndarray:
    """A rotation whose third column is the unit vector along ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or not np.linalg.norm(a) > 0:
        raise ValueError(f"axis: expected a non-zero 3-vector, got {axis!r}")
    w = a / np.linalg.norm(a)
    helper = np.eye(3)[int(np.argmin(np.abs(w)))]
    x = np.cross(helper, w)
    x /= np.linalg.norm(x)
    y = np.cross(w, x)
    return np.stack([x, y, w], axis=1)


def cylinder(
    radius_mm: float,
    height_mm: float,
    density: float = 1.0,
    centre_mm=(0.0, 0.0, 0.0),
    axis=(0.0, 0.0, 1.0),
) -> EllipsoidPhantom:
    """A uniform circular cylinder: ``radius_mm``, full ``height_mm`` along ``axis``, centred at
    ``centre_mm`` (mm).  Its chords are exact (infinite cylinder clipped by the end planes)."""
    r = float(radius_mm)
    h = float(height_mm)
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"radius_mm: expected a positive number, got {radius_mm!r}")
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"height_mm: expected a positive number, got {height_mm!r}")
    return EllipsoidPhantom([Cylinder(centre_mm, (r, r, 0.5 * h), _axis_rotation(axis), density)])
