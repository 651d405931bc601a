"""A projector pair as one value: ``A = cbct.Projector(geometry, grid)``, ``A(x)``, ``A.T(y)``.

For writing reconstruction algorithms of one's own (as tomosipo's ``ts.operator``): the object
holds the geometry, the grid, the method and the device, applies
:func:`cbct.forward_project` and its exact transpose :func:`cbct.backproject`, and turns into a
:class:`scipy.sparse.linalg.LinearOperator` for scipy's solvers (``lsqr``, ``lsmr``, ``cg``)::

    A = cbct.Projector(geometry, grid, method="joseph")
    x = scipy.sparse.linalg.lsqr(A.as_linear_operator(), projections.ravel(), iter_lim=20)[0]
    volume = x.reshape(A.domain_shape)

``A[views]`` is the pair for a subset of the views (ordered-subsets methods).

Units as for the functions: volumes in attenuation per mm, projections in line-integral units
(attenuation x mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .device import resolve_device
from .geometry import Geometry, VolumeGrid, _check_geometry, _check_grid
from .frameworks import framework_arrays  # torch / CuPy / JAX arrays in, the same kind out

__all__ = ["Projector"]

#: the methods that have a matched transpose (cbct.backproject)
MATCHED_METHODS = ("siddon", "joseph")


@dataclass(frozen=True, eq=False)
class Projector:
    """The matched pair ``A`` (:func:`cbct.forward_project`) and ``A.T``
    (:func:`cbct.backproject`) for one geometry and grid.

    Parameters
    ----------
    geometry : Geometry
        Per-view source and detector poses (mm).
    grid : VolumeGrid
        The volume's voxels (mm).
    method : ``"siddon"`` or ``"joseph"``
        Exact intersection lengths of the voxel-constant volume, or the trilinear interpolant
        sampled on planes of each ray's dominant axis (``n_steps`` planes per axis; default
        ``2 * max(grid.shape)``; ``"voxel-centres"``: one plane per voxel centre, ASTRA's rule).
    device : None, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``
        Where both run (None: CUDA if present, else the CPU); fixed when the object is made.
    """

    geometry: Geometry
    grid: VolumeGrid
    method: str = "siddon"
    n_steps: int | str | None = None
    device: str | None = None

    def __post_init__(self):
        from .projectors import _ray_sampling

        object.__setattr__(self, "geometry", _check_geometry(self.geometry))
        object.__setattr__(self, "grid", _check_grid(self.grid))
        if self.method not in MATCHED_METHODS:
            raise ValueError(f"method: expected one of {', '.join(repr(m) for m in MATCHED_METHODS)} (the methods "
                             f"with a matched transpose), got {self.method!r}")
        steps, _ = _ray_sampling(self.method, self.n_steps, None, self.grid)
        if self.method == "joseph" and self.n_steps == "voxel-centres":
            steps = "voxel-centres"  # kept as given: the calls below resolve it again
        object.__setattr__(self, "n_steps", steps if self.method == "joseph" else None)
        object.__setattr__(self, "device", resolve_device(self.device))

    @property
    def domain_shape(self) -> tuple[int, int, int]:
        """Shape of the volumes ``A`` takes: ``(nz, ny, nx)``."""
        return self.grid.shape

    @property
    def range_shape(self) -> tuple[int, int, int]:
        """Shape of the projections ``A`` returns: ``(n_views, nv, nu)``."""
        return (self.geometry.n_views, *self.geometry.shape)

    def _steps(self) -> dict:
        return {} if self.n_steps is None else {"n_steps": self.n_steps}

    @framework_arrays(1)
    def __call__(self, volume, return_device: bool = False):
        """``A x``: the line integrals of ``volume`` (numpy or ``wp.array``, ``domain_shape``)."""
        from .projectors import forward_project

        return forward_project(volume, self.geometry, self.grid, method=self.method, device=self.device,
                               return_device=return_device, **self._steps())

    forward = __call__

    @framework_arrays(1)
    def adjoint(self, projections, return_device: bool = False):
        """``A^T y``: the matched backprojection of ``projections`` (``range_shape``)."""
        from .projectors import backproject

        return backproject(projections, self.geometry, self.grid, method=self.method, device=self.device,
                           return_device=return_device, **self._steps())

    def __getitem__(self, views) -> "Projector":
        """The pair for a subset of the views (integer, slice, index array or boolean mask, as
        :meth:`Geometry.__getitem__`): ``A[views](x)`` is ``A(x)[views]``; what ordered-subsets
        methods apply one subset at a time."""
        return Projector(self.geometry[views], self.grid, self.method, self.n_steps, self.device)

    @property
    def T(self) -> "_Transpose":
        """The transpose as an operator of its own (``A.T(y)``; ``A.T.T`` is ``A``)."""
        return _Transpose(self)

    def as_linear_operator(self):
        """A :class:`scipy.sparse.linalg.LinearOperator` on flat float32 vectors (host arrays):
        ``matvec`` is ``A``, ``rmatvec`` its transpose."""
        from scipy.sparse.linalg import LinearOperator

        n_in, n_out = int(np.prod(self.domain_shape)), int(np.prod(self.range_shape))

        def matvec(x):
            return self(np.asarray(x, dtype=np.float32).reshape(self.domain_shape)).ravel()

        def rmatvec(y):
            return self.adjoint(np.asarray(y, dtype=np.float32).reshape(self.range_shape)).ravel()

        return LinearOperator((n_out, n_in), matvec=matvec, rmatvec=rmatvec, dtype=np.float32)

    def __repr__(self) -> str:
        steps = f", n_steps={self.n_steps!r}" if self.n_steps is not None else ""
        return (f"Projector({self.geometry.n_views} views of {self.geometry.nu}x{self.geometry.nv}, grid "
                f"{'x'.join(str(n) for n in self.grid.shape[::-1])}, method={self.method!r}{steps}, "
                f"device={self.device!r})")


@dataclass(frozen=True, eq=False)
class _Transpose:
    """``A.T`` of a :class:`Projector`: backprojection as the forward map."""

    of: Projector

    @property
    def domain_shape(self):
        return self.of.range_shape

    @property
    def range_shape(self):
        return self.of.domain_shape

    @framework_arrays(1)
    def __call__(self, projections, return_device: bool = False):
        return self.of.adjoint(projections, return_device=return_device)

    @property
    def T(self) -> Projector:
        return self.of
