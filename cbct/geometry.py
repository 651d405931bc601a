"""Cone-beam geometry: per-view source/detector poses and the volume grid.

Conventions, shared by every part of the package (ARCHITECTURE.md repeats them):

* millimetres and radians; right-handed world frame with the isocentre at the origin;
* a *view* is the source position ``s``, the detector centre ``d`` and two detector axes ``u``
  (along increasing column index) and ``v`` (along increasing row index), each as long as one
  pixel pitch -- the ASTRA ``cone_vec`` convention;
* pixel (row ``j``, column ``i``) is centred at ``d + (i - (nu-1)/2) u + (j - (nv-1)/2) v``;
* projections are ``(n_views, nv, nu)`` and volumes ``(nz, ny, nx)``, float32, C order;
* the 3x4 projection matrix maps ``(x, y, z, 1)`` to ``(i w, j w, w)`` in pixel indices with
  ``w`` = depth along the detector normal divided by the depth of the isocentre.

Both types are small immutable values: every operation returns a new object.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

__all__ = [
    "Geometry",
    "VolumeGrid",
    "circular_geometry",
    "rotation_matrix",
    "rigid_motion",
    "concatenate",
]

# Relative tolerances for degenerate geometry: detector axes closer to parallel than this, or a
# source closer to the detector plane than this fraction of its distance scale, are rejected.
_PARALLEL_TOL = 1e-9
_PLANE_TOL = 1e-9


def _as_vectors(name: str, value, n: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1 and arr.shape == (3,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (n_views, 3), got {np.shape(value)}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} views to match the source array, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values (NaN or Inf)")
    return arr


def _as_poses(name: str, value, n: int | None = None) -> np.ndarray:
    """``(n_views, 4, 4)`` float64 rigid-transform stack; errors name ``name``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected 4x4 poses, got {type(value).__name__}") from None
    if arr.shape == (4, 4):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or arr.shape[0] == 0:
        raise ValueError(f"{name}: expected shape (n_views, 4, 4), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} poses to match source_poses, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values (NaN or Inf)")
    if not np.allclose(arr[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
        raise ValueError(f"{name}: bottom row must be (0, 0, 0, 1) (homogeneous rigid transforms)")
    return arr


# Warp arrays hold their strides in bytes as 32-bit integers: one detector image or one volume
# plane of float32 quads (16 bytes a sample, as the quad samplers store them) must stay below
# 2**31 bytes, i.e. 2**26 samples (8192 x 8192) with a margin for padding.
MAX_PLANE_ELEMENTS = 2**26


def _check_shape(shape) -> tuple[int, int]:
    try:
        nv, nu = (int(x) for x in shape)
    except (TypeError, ValueError):
        raise ValueError(f"detector shape: expected (nv, nu) of two positive integers, got {shape!r}") from None
    if nv <= 0 or nu <= 0 or (nv, nu) != tuple(shape):
        raise ValueError(f"detector shape: expected (nv, nu) of two positive integers, got {shape!r}")
    if nv * nu > MAX_PLANE_ELEMENTS:
        raise ValueError(f"detector shape: expected at most {MAX_PLANE_ELEMENTS} pixels (nv x nu), got {nv} x {nu}")
    return nv, nu


@dataclass(frozen=True, eq=False)
class Geometry:
    """A stack of cone-beam views with one detector shape.

    Attributes
    ----------
    source, detector, u, v : ndarray, shape (n_views, 3), float64, mm
        Source position, detector centre, and the pixel-pitch-scaled column (``u``) and row
        (``v``) axes of each view.
    shape : (nv, nu)
        Detector rows and columns.

    Build one with :func:`circular_geometry`, :meth:`from_vectors`, :meth:`from_cone_vec` or
    :meth:`from_matrices`; convert with :meth:`to_cone_vec` and :meth:`to_matrices`.
    """

    source: np.ndarray
    detector: np.ndarray
    u: np.ndarray
    v: np.ndarray
    shape: tuple[int, int]

    def __post_init__(self):
        source = _as_vectors("source", self.source)
        n = source.shape[0]
        if n == 0:
            raise ValueError("geometry: empty (no views)")
        detector = _as_vectors("detector", self.detector, n)
        u = _as_vectors("u", self.u, n)
        v = _as_vectors("v", self.v, n)
        shape = _check_shape(self.shape)

        normal = np.cross(u, v)
        nlen = np.linalg.norm(normal, axis=1)
        scale = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
        bad = np.flatnonzero(~(nlen > _PARALLEL_TOL * np.maximum(scale, 1e-300)))
        if bad.size:
            raise ValueError(
                f"geometry: detector axes u and v are parallel or zero in view {int(bad[0])} "
                f"({bad.size} view(s) in all)"
            )
        normal = normal / nlen[:, None]
        dist = np.einsum("ij,ij->i", detector - source, normal)
        ref = np.linalg.norm(detector - source, axis=1) + np.sqrt(scale)
        bad = np.flatnonzero(np.abs(dist) <= _PLANE_TOL * ref)
        if bad.size:
            raise ValueError(
                f"geometry: source lies on the detector plane in view {int(bad[0])} "
                f"({bad.size} view(s) in all)"
            )
        for name, arr in (("source", source), ("detector", detector), ("u", u), ("v", v)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "shape", shape)

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_vectors(cls, source, detector, u, v, shape) -> "Geometry":
        """Geometry from per-view arrays (each ``(n_views, 3)`` in mm, or ``(3,)`` for one view)."""
        return cls(source, detector, u, v, shape)

    @classmethod
    def from_cone_vec(cls, rows, shape) -> "Geometry":
        """Geometry from ASTRA ``cone_vec`` rows ``(n_views, 12)``: ``s, d, u, v``.

        ``shape`` is ``(nv, nu)``, ASTRA's ``(det_row_count, det_col_count)``.
        """
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim == 1 and rows.shape == (12,):
            rows = rows[None, :]
        if rows.ndim != 2 or rows.shape[1] != 12:
            raise ValueError(f"cone_vec rows: expected shape (n_views, 12), got {rows.shape}")
        return cls(rows[:, 0:3], rows[:, 3:6], rows[:, 6:9], rows[:, 9:12], shape)

    @classmethod
    def from_matrices(cls, matrices, shape, source_to_detector_mm=None) -> "Geometry":
        """Geometry from 3x4 projection matrices ``(n_views, 3, 4)`` in pixel indices.

        A projection matrix fixes the source and the rays but not how far away the detector
        is (any plane parallel to it, with proportionally scaled pixels, gives the same
        matrix).  ``source_to_detector_mm`` (scalar or per view) sets that distance along the
        detector normal; by default the detector is placed at the depth of the isocentre
        (a virtual detector through the origin), which reconstructs identically.

        The overall scale and sign of each matrix are free: it is normalised so that the
        isocentre has ``w > 0``.
        """
        P = np.asarray(matrices, dtype=np.float64)
        if P.ndim == 2 and P.shape == (3, 4):
            P = P[None]
        if P.ndim != 3 or P.shape[1:] != (3, 4):
            raise ValueError(f"projection matrices: expected shape (n_views, 3, 4), got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise ValueError("projection matrices: contain non-finite values (NaN or Inf)")
        nv, nu = _check_shape(shape)
        # The isocentre projects with w = P[2, 3]; it must be in front of the source.
        w_iso = P[:, 2, 3]
        bad = np.flatnonzero(w_iso == 0)
        if bad.size:
            raise ValueError(f"projection matrices: isocentre lies on the source plane in view {int(bad[0])}")
        P = P * np.sign(w_iso)[:, None, None]
        M = P[:, :, :3]
        if np.any(np.abs(np.linalg.det(M)) < 1e-300):
            raise ValueError("projection matrices: left 3x3 block is singular (not a cone-beam projection)")
        Minv = np.linalg.inv(M)
        source = -np.einsum("nij,nj->ni", Minv, P[:, :, 3])
        # Points s + Minv @ (i, j, 1) have w = 1: a detector plane whose pixel grid is affine.
        ci, cj = (nu - 1) / 2.0, (nv - 1) / 2.0
        u = Minv[:, :, 0]
        v = Minv[:, :, 1]
        centre_dir = Minv @ np.array([ci, cj, 1.0])
        normal = np.cross(u, v)
        normal /= np.linalg.norm(normal, axis=1)[:, None]
        depth = np.einsum("ij,ij->i", centre_dir, normal)
        # Orient the normal from the source towards the detector.
        normal *= np.sign(depth)[:, None]
        depth = np.abs(depth)
        if source_to_detector_mm is None:
            # w = 1 plane is, by the normalisation convention, at the isocentre's depth
            iso_depth = np.einsum("ij,ij->i", -source, normal)
            target = iso_depth
        else:
            target = np.broadcast_to(np.asarray(source_to_detector_mm, dtype=np.float64), depth.shape)
        if np.any(~(target > 0)):
            raise ValueError("source_to_detector_mm: expected positive distances (and the isocentre in front of the source)")
        k = target / depth
        return cls(source, source + k[:, None] * centre_dir, k[:, None] * u, k[:, None] * v, (nv, nu))

    @classmethod
    def from_poses(cls, source_poses, detector_poses, detector_shape, pitch) -> "Geometry":
        """Geometry from rigid 4x4 poses of the source and the detector, as robots return them.

        Parameters
        ----------
        source_poses : (n_views, 4, 4) or (4, 4)
            World poses of the source frame (mm).  Only the origin, the focal spot, is used:
            a point source has no orientation (the UTR's tube frame, whose x axis is the central
            ray, and any other frame give the same view).
        detector_poses : (n_views, 4, 4) or (4, 4)
            World poses of the detector frame (mm): origin at the detector centre, x axis the
            detector ``u`` direction (increasing column index), y axis ``v`` (increasing row
            index), z axis ``u x v``, the detector normal.  For a detector facing the source
            (as the PA-10 holds it, :mod:`robots.views`) z points towards the source, so the
            beam travels along -z.  The rotation part must be orthonormal (1e-6).
        detector_shape : (nv, nu)
            Detector rows and columns.
        pitch : float, (du, dv) or (n_views, 2)
            Pixel pitch along ``u`` and ``v`` (mm).

        Returns ``Geometry(s, d, du * x, dv * y, detector_shape)``; :meth:`to_poses` is the inverse.
        """
        S = _as_poses("source_poses", source_poses)
        D = _as_poses("detector_poses", detector_poses, S.shape[0])
        R = D[:, :3, :3]
        err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        bad = np.flatnonzero(~(err <= 1e-6))
        if bad.size:
            raise ValueError(
                f"detector_poses: rotation part is not orthonormal in view {int(bad[0])} "
                f"(max |R^T R - I| = {err[bad[0]]:.3g})"
            )
        try:
            du_dv = np.asarray(pitch, dtype=np.float64)
            du_dv = np.broadcast_to(du_dv if du_dv.ndim == 2 else np.atleast_1d(du_dv), (S.shape[0], 2))
        except (TypeError, ValueError):
            raise ValueError(f"pitch: expected (du, dv) or (n_views, 2) in mm, got {np.shape(pitch)}") from None
        if not np.all(np.isfinite(du_dv) & (du_dv > 0)):
            raise ValueError("pitch: expected positive finite pixel pitches in mm")
        return cls(S[:, :3, 3], D[:, :3, 3], du_dv[:, :1] * R[:, :, 0], du_dv[:, 1:] * R[:, :, 1], detector_shape)

    def to_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(source_poses, detector_poses)``, each ``(n_views, 4, 4)``: the inverse of :meth:`from_poses`.

        The detector frame has the axes ``u/|u|``, ``v/|v|`` and ``u x v`` (see :meth:`from_poses`);
        the source frame is the detector frame moved to the focal spot.  Raises ``ValueError``
        if ``u`` and ``v`` are not perpendicular (relative 1e-6): such a detector is no rigid pose.
        Pixel pitches are :attr:`pixel_pitch_mm`.
        """
        uh = self.u / np.linalg.norm(self.u, axis=1)[:, None]
        vh = self.v / np.linalg.norm(self.v, axis=1)[:, None]
        skew = np.abs(np.einsum("ij,ij->i", uh, vh))
        bad = np.flatnonzero(skew > 1e-6)
        if bad.size:
            raise ValueError(f"geometry: detector axes u and v are not perpendicular in view {int(bad[0])} "
                             f"(|cos| = {skew[bad[0]]:.3g}), so there is no rigid detector pose")
        n = self.n_views
        D = np.zeros((n, 4, 4))
        D[:, :3, 0], D[:, :3, 1] = uh, vh
        D[:, :3, 2] = np.cross(uh, vh)
        D[:, :3, 3], D[:, 3, 3] = self.detector, 1.0
        S = D.copy()
        S[:, :3, 3] = self.source
        return S, D

    # -- basic properties ---------------------------------------------------------------------
    @property
    def n_views(self) -> int:
        return self.source.shape[0]

    def __len__(self) -> int:
        return self.n_views

    # the shape's axes by name (as VolumeGrid's nx, ny, nz): one-line properties, nothing to share
    @property
    def nv(self) -> int:
        return self.shape[0]

    @property
    def nu(self) -> int:
        return self.shape[1]

    @property
    def normal(self) -> np.ndarray:
        """Unit detector normals ``(n_views, 3)``, pointing from the source towards the detector."""
        n = np.cross(self.u, self.v)
        n /= np.linalg.norm(n, axis=1)[:, None]
        sign = np.sign(np.einsum("ij,ij->i", self.detector - self.source, n))
        return n * sign[:, None]

    @property
    def source_to_detector_mm(self) -> np.ndarray:
        """Perpendicular source-to-detector-plane distance of each view (mm)."""
        return np.einsum("ij,ij->i", self.detector - self.source, self.normal)

    @property
    def source_to_isocentre_mm(self) -> np.ndarray:
        """Depth of the isocentre (origin) along the detector normal from the source (mm)."""
        return np.einsum("ij,ij->i", -self.source, self.normal)

    @property
    def pixel_pitch_mm(self) -> np.ndarray:
        """``(n_views, 2)``: lengths of ``u`` and ``v`` (mm)."""
        return np.stack([np.linalg.norm(self.u, axis=1), np.linalg.norm(self.v, axis=1)], axis=1)

    def pixel_centres(self, view: int) -> np.ndarray:
        """World positions ``(nv, nu, 3)`` of the pixel centres of one view (mm)."""
        nv, nu = self.shape
        i = np.arange(nu) - (nu - 1) / 2.0
        j = np.arange(nv) - (nv - 1) / 2.0
        return (
            self.detector[view][None, None, :]
            + i[None, :, None] * self.u[view][None, None, :]
            + j[:, None, None] * self.v[view][None, None, :]
        )

    # -- conversions --------------------------------------------------------------------------
    def to_cone_vec(self) -> np.ndarray:
        """ASTRA ``cone_vec`` rows ``(n_views, 12)``: ``s, d, u, v`` (mm)."""
        return np.concatenate([self.source, self.detector, self.u, self.v], axis=1)

    def to_matrices(self) -> np.ndarray:
        """3x4 projection matrices ``(n_views, 3, 4)`` mapping ``(x, y, z, 1)`` to ``(i w, j w, w)``.

        ``i``/``j`` are column/row pixel indices; ``w`` is depth along the detector normal over
        the isocentre's depth.  Raises ``ValueError`` if the isocentre is not in front of a
        source (the normalisation would be undefined).
        """
        nv, nu = self.shape
        iso_depth = self.source_to_isocentre_mm
        bad = np.flatnonzero(~(iso_depth > 0))
        if bad.size:
            raise ValueError(
                f"geometry: isocentre is not in front of the source in view {int(bad[0])}; "
                "projection matrices are normalised by its depth"
            )
        # Columns u, v, d - s: (a, b, 1) * t = B^-1 (X - s) with (a, b) offsets from the centre.
        B = np.stack([self.u, self.v, self.detector - self.source], axis=2)
        Binv = np.linalg.inv(B)
        C = np.array([[1.0, 0.0, (nu - 1) / 2.0], [0.0, 1.0, (nv - 1) / 2.0], [0.0, 0.0, 1.0]])
        KR = C[None] @ Binv
        P = np.concatenate([KR, -np.einsum("nij,nj->ni", KR, self.source)[:, :, None]], axis=2)
        # Third row of Binv (X - s) = depth(X) / depth(detector); rescale to depth / depth(iso).
        return P * (self.source_to_detector_mm / iso_depth)[:, None, None]

    # -- composition --------------------------------------------------------------------------
    def __getitem__(self, index) -> "Geometry":
        """Subset of views by integer, slice, index array or boolean mask."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        idx = np.arange(self.n_views)[index]
        if idx.size == 0:
            raise ValueError("geometry: subset selects no views")
        return Geometry(self.source[idx], self.detector[idx], self.u[idx], self.v[idx], self.shape)

    def transformed(self, rotation=None, translation=None) -> "Geometry":
        """Apply the rigid motion ``x -> R x + t`` to every view (the whole scanner moves).

        ``rotation`` is a 3x3 rotation matrix (or a 4x4 homogeneous transform, in which case
        ``translation`` must be omitted); ``translation`` is in mm.
        """
        R, t = rigid_motion(rotation, translation)
        return Geometry(self.source @ R.T + t, self.detector @ R.T + t, self.u @ R.T, self.v @ R.T, self.shape)

    def with_poses(self, source=None, detector=None, u=None, v=None) -> "Geometry":
        """A copy with some per-view arrays replaced (e.g. perturbed poses)."""
        return Geometry(
            self.source if source is None else source,
            self.detector if detector is None else detector,
            self.u if u is None else u,
            self.v if v is None else v,
            self.shape,
        )

    def __eq__(self, other) -> bool:
        if not isinstance(other, Geometry):
            return NotImplemented
        return self.shape == other.shape and all(
            np.array_equal(getattr(self, k), getattr(other, k)) for k in ("source", "detector", "u", "v")
        )

    __hash__ = None  # mutable-free but array-valued: equality by content, not hashable

    def __repr__(self) -> str:
        return f"Geometry(n_views={self.n_views}, shape={self.shape})"


def concatenate(geometries: Iterable[Geometry]) -> Geometry:
    """Stack the views of several geometries with the same detector shape."""
    geometries = list(geometries)
    if not geometries:
        raise ValueError("concatenate: no geometries given")
    shape = geometries[0].shape
    for k, g in enumerate(geometries):
        if g.shape != shape:
            raise ValueError(f"concatenate: geometry {k} has detector shape {g.shape}, expected {shape}")
    return Geometry(
        *(np.concatenate([getattr(g, k) for g in geometries]) for k in ("source", "detector", "u", "v")),
        shape,
    )


def _check_geometry(geometry) -> Geometry:
    """``geometry`` if it is a :class:`Geometry`, else a ``ValueError`` naming the argument."""
    if not isinstance(geometry, Geometry):
        raise ValueError(f"geometry: expected a cbct.Geometry, got {type(geometry).__name__}")
    return geometry


def _check_grid(grid) -> VolumeGrid:
    """``grid`` if it is a :class:`VolumeGrid`, else a ``ValueError`` naming the argument."""
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a cbct.VolumeGrid, got {type(grid).__name__}")
    return grid


def _pair(name: str, value, what: str) -> np.ndarray:
    """A scalar or two finite numbers as a float64 array of 2; errors name ``name``."""
    try:
        arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected {what} in mm, got {value!r}") from None
    if arr.ndim != 1 or arr.size not in (1, 2) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected {what} in mm, got {value!r}")
    return np.broadcast_to(arr, (2,))


def circular_geometry(
    angles_rad,
    source_to_isocentre_mm: float,
    source_to_detector_mm: float,
    pixel_pitch_mm,
    shape,
    detector_offset_mm=(0.0, 0.0),
) -> Geometry:
    """Circular trajectory about +z.

    View angle ``beta`` puts the source at ``SID (cos b, sin b, 0)`` and the detector centre at
    ``-(SDD - SID) (cos b, sin b, 0)``, with ``u = du (-sin b, cos b, 0)`` and ``v = dv (0, 0, 1)``.

    Parameters
    ----------
    angles_rad : array of view angles (rad).
    source_to_isocentre_mm, source_to_detector_mm : SID and SDD (mm), SDD > SID > 0.
    pixel_pitch_mm : ``du`` or ``(du, dv)`` -- column and row pitch (mm).
    shape : ``(nv, nu)`` detector rows and columns.
    detector_offset_mm : ``(offset_u, offset_v)`` shift of the detector centre along the unit
        ``u`` and ``v`` directions (mm), e.g. for an offset-detector (half-fan) scan.
    """
    beta = np.atleast_1d(np.asarray(angles_rad, dtype=np.float64))
    if beta.ndim != 1 or beta.size == 0:
        raise ValueError("angles_rad: expected a non-empty 1-D array of angles")
    if not np.all(np.isfinite(beta)):
        raise ValueError("angles_rad: contains non-finite values")
    sid = float(source_to_isocentre_mm)
    sdd = float(source_to_detector_mm)
    if not (sid > 0 and np.isfinite(sid)):
        raise ValueError(f"source_to_isocentre_mm: expected a positive number, got {source_to_isocentre_mm}")
    if not (sdd > sid and np.isfinite(sdd)):
        raise ValueError(
            f"source_to_detector_mm: expected a number larger than source_to_isocentre_mm ({sid}), got {sdd}"
        )
    pitch = _pair("pixel_pitch_mm", pixel_pitch_mm, "du or (du, dv)")
    if not np.all(pitch > 0):
        raise ValueError(f"pixel_pitch_mm: expected positive pitch(es), got {pixel_pitch_mm}")
    du, dv = float(pitch[0]), float(pitch[1])
    off = _pair("detector_offset_mm", detector_offset_mm, "(offset_u, offset_v)")
    c, s = np.cos(beta), np.sin(beta)
    zero = np.zeros_like(beta)
    radial = np.stack([c, s, zero], axis=1)
    u_hat = np.stack([-s, c, zero], axis=1)
    v_hat = np.stack([zero, zero, np.ones_like(beta)], axis=1)
    source = sid * radial
    detector = -(sdd - sid) * radial + off[0] * u_hat + off[1] * v_hat
    return Geometry(source, detector, du * u_hat, dv * v_hat, shape)


def rigid_motion(rotation=None, translation=None) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(R, t)`` of the rigid motion ``x -> R x + t``.

    ``rotation``: a 3x3 proper rotation (default identity) or a 4x4 homogeneous transform, in
    which case ``translation`` (mm, default zero) must be omitted.  Raises ``ValueError`` naming
    what is wrong (shapes, non-finite values, not a rotation).
    """
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
    if R.shape == (4, 4):
        if translation is not None:
            raise ValueError("transformed: give either a 4x4 transform or rotation + translation")
        R, t = R[:3, :3], R[:3, 3]
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"transformed: expected a 3x3 rotation and a 3-vector (mm), got {R.shape} and {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise ValueError("transformed: rotation and translation must be finite")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise ValueError("transformed: rotation is not a proper rotation matrix (R R^T = I, det R = +1)")
    return R, t


def rotation_matrix(axis, angle_rad: float) -> np.ndarray:
    """3x3 rotation by ``angle_rad`` about ``axis`` (right-hand rule; Rodrigues' formula)."""
    a = np.asarray(axis, dtype=np.float64)
    norm = np.linalg.norm(a)
    if a.shape != (3,) or not norm > 0:
        raise ValueError(f"rotation_matrix: axis must be a non-zero 3-vector, got {axis!r}")
    a = a / norm
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1 - np.cos(angle_rad)) * (K @ K)


def _triple(name: str, value, kind=float) -> tuple:
    try:
        arr = np.atleast_1d(np.asarray(value))
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a scalar or 3 numbers, got {value!r}") from None
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name}: expected a scalar or 3 numbers, got {value!r}")
    if arr.shape == (1,):
        arr = np.repeat(arr, 3)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected a scalar or 3 values, got {value!r}")
    return tuple(kind(x) for x in arr)


# Voxel sizes the float32 kernels resolve (1 nm to 1 km): outside, positions and their
# differences lose all precision or underflow to zero.
VOXEL_SIZE_RANGE_MM = (1e-6, 1e6)
_MAX_GRID_SIDE = 2**31 - 1


@dataclass(frozen=True)
class VolumeGrid:
    """A regular voxel grid in the world frame.

    Attributes
    ----------
    shape : (nz, ny, nx)
        Array shape of volumes on this grid (C order, x fastest).
    voxel_size_mm : (dx, dy, dz)
        Voxel edge lengths in world axis order (mm).
    origin_mm : (x, y, z)
        World position of the centre of voxel ``[0, 0, 0]`` (mm).  Default: the grid is
        centred on the isocentre, i.e. ``-(n - 1) / 2 * voxel_size`` per axis.

    ``VolumeGrid(512, 0.5)`` is a centred 512^3 grid of 0.5 mm voxels; its origin is
    ``(-127.75,) * 3``, the appendix's ``isocenter`` value.
    """

    shape: tuple[int, int, int]
    voxel_size_mm: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin_mm: tuple[float, float, float] | None = None

    def __post_init__(self):
        shape = _triple("grid shape", self.shape, int)
        if any(n <= 0 for n in shape) or not np.allclose(np.atleast_1d(self.shape), np.atleast_1d(self.shape).astype(int)):
            raise ValueError(f"grid shape: expected positive integers (nz, ny, nx), got {self.shape!r}")
        if any(n > _MAX_GRID_SIDE for n in shape) or shape[1] * shape[2] > MAX_PLANE_ELEMENTS:
            raise ValueError(f"grid shape: expected at most {_MAX_GRID_SIDE} voxels a side and {MAX_PLANE_ELEMENTS} a "
                             f"plane (ny x nx; the kernels index in 32-bit integers), got {shape}")
        size = _triple("voxel_size_mm", self.voxel_size_mm)
        if not all(np.isfinite(s) and s > 0 for s in size):
            raise ValueError(f"voxel_size_mm: expected positive finite sizes, got {self.voxel_size_mm!r}")
        if not all(VOXEL_SIZE_RANGE_MM[0] <= s <= VOXEL_SIZE_RANGE_MM[1] for s in size):
            # the kernels work in float32: a size like 1e-320 is zero there and gives an all-zero volume
            raise ValueError(f"voxel_size_mm: expected sizes from {VOXEL_SIZE_RANGE_MM[0]:g} to "
                             f"{VOXEL_SIZE_RANGE_MM[1]:g} mm, got {self.voxel_size_mm!r}")
        if self.origin_mm is None:
            nz, ny, nx = shape
            origin = tuple(-(n - 1) / 2.0 * s for n, s in zip((nx, ny, nz), size))
        else:
            origin = _triple("origin_mm", self.origin_mm)
            if not all(np.isfinite(o) for o in origin):
                raise ValueError(f"origin_mm: expected finite values, got {self.origin_mm!r}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "voxel_size_mm", size)
        object.__setattr__(self, "origin_mm", origin)

    @property
    def nx(self) -> int:
        return self.shape[2]

    @property
    def ny(self) -> int:
        return self.shape[1]

    @property
    def nz(self) -> int:
        return self.shape[0]

    @property
    def n_voxels(self) -> int:
        return self.nx * self.ny * self.nz

    @property
    def centre_mm(self) -> np.ndarray:
        """World position of the grid's centre (x, y, z), mm."""
        n = np.array([self.nx, self.ny, self.nz], dtype=np.float64)
        return np.asarray(self.origin_mm) + (n - 1) / 2.0 * np.asarray(self.voxel_size_mm)

    @property
    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Outer corners (min, max) of the voxel grid, each (x, y, z) in mm (voxel edges)."""
        size = np.asarray(self.voxel_size_mm)
        lo = np.asarray(self.origin_mm) - size / 2.0
        hi = lo + size * np.array([self.nx, self.ny, self.nz])
        return lo, hi

    def axes_mm(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel-centre coordinates along x, y and z (three 1-D arrays, mm)."""
        return tuple(
            o + s * np.arange(n) for o, s, n in zip(self.origin_mm, self.voxel_size_mm, (self.nx, self.ny, self.nz))
        )

    def world_to_index(self, points_xyz) -> np.ndarray:
        """Continuous voxel indices ``(..., 3)`` in (ix, iy, iz) order for world points ``(..., 3)``."""
        p = np.asarray(points_xyz, dtype=np.float64)
        return (p - np.asarray(self.origin_mm)) / np.asarray(self.voxel_size_mm)

    def index_to_world(self, index_xyz) -> np.ndarray:
        """World points for continuous voxel indices in (ix, iy, iz) order."""
        i = np.asarray(index_xyz, dtype=np.float64)
        return np.asarray(self.origin_mm) + i * np.asarray(self.voxel_size_mm)

    def slab(self, z_start: int, z_stop: int) -> "VolumeGrid":
        """The sub-grid of slices ``z_start:z_stop`` (same voxels, shifted origin)."""
        if not (0 <= z_start < z_stop <= self.nz):
            raise ValueError(f"slab: expected 0 <= z_start < z_stop <= {self.nz}, got {z_start}:{z_stop}")
        ox, oy, oz = self.origin_mm
        return VolumeGrid(
            (z_stop - z_start, self.ny, self.nx), self.voxel_size_mm, (ox, oy, oz + z_start * self.voxel_size_mm[2])
        )

    def check_volume(self, volume, name: str = "volume") -> None:
        """Raise ``ValueError`` unless ``volume`` has this grid's shape."""
        if tuple(np.shape(volume)) != self.shape:
            raise ValueError(f"{name}: expected shape {self.shape} (nz, ny, nx) for this grid, got {np.shape(volume)}")
