"""Two-robot view solver: a cone-beam view -> (UTR, PA-10) joint configurations that realise it.

Views come in as poses and go out as poses (4x4 world <- frame matrices, mm): the focal spot and
the detector frame (centre; x along ``u``, the columns; y along ``v``, the rows; z = u x v
towards the source), the convention of ``cbct.Geometry.from_poses`` / ``to_poses`` (a view is the source ``s``, the
detector centre ``d`` and the detector axes ``u``, ``v``, as in :mod:`cbct.geometry`).
:func:`solve_poses` (or :func:`solve_view_arrays` for ``s, d, u, v`` arrays) solves both robots'
IK; :func:`realised_poses` is the forward kinematics back (``cbct.Geometry.from_poses`` turns its
poses into views, on the CT side).  :func:`solve_views` takes anything with ``source``,
``detector``, ``u`` and ``v`` arrays, such as a ``cbct.Geometry``, without importing it.

* The **UTR** puts its focal spot at ``s`` and points the central ray at the detector centre
  ``d`` (:meth:`robots.utr.UTR.ik`).
* The **PA-10** holds the detector with the mount of :class:`RoomPlacement`: the detector centre
  sits ``detector_offset_mm`` along the flange z axis, the detector's ``u`` direction is the
  flange x axis and ``v`` the flange y axis, so the detector normal ``u x v`` is the flange z axis
  and must point towards the source (the detector faces the source; the PA-10 holds it by its
  back).  ``u`` and ``v`` must be perpendicular -- a rigid panel cannot realise a skewed view.

Room (world) frame: isocentre at the origin, **+y up** (vertical), the patient lying along z on a
table below the isocentre, so a circular scan about +z (:func:`cbct.circular_geometry`) is a gantry rotation about the
patient's long axis; view angle beta = -90 deg puts the source straight below the isocentre (the
UTR's home ground) and the detector above.  :func:`default_placement` is a sensible room for a
patient on a table at the isocentre:

* UTR base 1150 mm below the isocentre, its axes aligned with the room's (base y = up), so at
  the home pose the focal spot is 650 mm below the isocentre, and the vertical stage (0..800 mm)
  brings it up to isocentre height and above for lateral views;
* PA-10 on a pedestal at the head end of the table: base 250 mm below the isocentre height (so
  the shoulder is 67 mm above it) and 450 mm along +z (towards the head), joint 1 vertical,
  base x axis pointing along -z towards the isocentre, reaching over the patient;
* detector centre 100 mm in front of the flange.

With these defaults every view of the dissertation's reference circle (SID 647.7 mm, isocentre to
detector 520.7 mm) from beta = -190 deg to +10 deg (a 200 deg arc, enough for a short scan with
the reference detector's 19 deg fan) is reachable; views with the source more than about 150 mm
above the isocentre are not (the UTR's vertical stage tops out), nor, far round, the PA-10's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .chain import homogeneous
from .pa10 import PA10
from .utr import UTR

__all__ = ["RoomPlacement", "default_placement", "ViewSolutions", "solve_poses", "solve_view_arrays", "solve_views",
           "realised_poses", "detector_pose"]


@dataclass(frozen=True)
class RoomPlacement:
    """Where the two robots stand in the room and how they hold source and detector.

    Attributes
    ----------
    utr_base : (4, 4)
        World <- UTR base frame (mm).
    pa10_base : (4, 4)
        World <- PA-10 base frame (mm).
    detector_offset_mm : float
        Distance from the PA-10 flange to the detector centre along the flange z axis (mm).
    focal_spot_mm : (3,)
        Focal spot in the UTR's frame 5 (mm); default on the tube-tilt axis.
    utr_limits, pa10_limits : (n, 2) or None
        Joint limits; None uses each robot's defaults.
    """

    utr_base: np.ndarray = field(default_factory=lambda: homogeneous(translation=(0.0, -1150.0, 0.0)))
    pa10_base: np.ndarray = field(
        default_factory=lambda: homogeneous(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]), (0.0, -250.0, 450.0))
    )
    detector_offset_mm: float = 100.0
    focal_spot_mm: tuple = (0.0, 0.0, 0.0)
    utr_limits: np.ndarray | None = None
    pa10_limits: np.ndarray | None = None

    def __post_init__(self):
        if not (np.isfinite(self.detector_offset_mm) and self.detector_offset_mm >= 0):
            raise ValueError(f"detector_offset_mm: expected a non-negative number (mm), got {self.detector_offset_mm}")

    def utr(self) -> UTR:
        """The UTR placed in the room."""
        return UTR(base=self.utr_base, focal_spot_mm=self.focal_spot_mm, limits=self.utr_limits)

    def pa10(self) -> PA10:
        """The PA-10 placed in the room, with the detector mount as its tool."""
        return PA10(base=self.pa10_base, tool=homogeneous(translation=(0.0, 0.0, float(self.detector_offset_mm))),
                    limits=self.pa10_limits)


def default_placement(**changes) -> RoomPlacement:
    """The default room (module docstring); keyword arguments override fields of :class:`RoomPlacement`."""
    return RoomPlacement(**changes)


def detector_pose(detector, u, v) -> np.ndarray:
    """Detector frames ``(N, 4, 4)``: origin at the centre, axes (u, v, u x v) normalised.

    Raises ``ValueError`` if ``u`` and ``v`` are not perpendicular (relative 1e-6).
    """
    d = np.atleast_2d(np.asarray(detector, dtype=np.float64))
    uh = np.atleast_2d(np.asarray(u, dtype=np.float64))
    vh = np.atleast_2d(np.asarray(v, dtype=np.float64))
    uh = uh / np.linalg.norm(uh, axis=1)[:, None]
    vh = vh / np.linalg.norm(vh, axis=1)[:, None]
    skew = np.abs(np.einsum("ij,ij->i", uh, vh))
    bad = np.flatnonzero(skew > 1e-6)
    if bad.size:
        raise ValueError(f"detector axes: u and v are not perpendicular in view {int(bad[0])} (|cos| = {skew[bad[0]]:.3g})")
    T = np.zeros((d.shape[0], 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = uh, vh, np.cross(uh, vh)
    T[:, :3, 3] = d
    T[:, 3, 3] = 1.0
    return T


@dataclass(frozen=True, eq=False)
class ViewSolutions:
    """Solutions of the two-robot view problem for each view of a geometry.

    Attributes
    ----------
    utr : list of (k_i, 5) arrays -- UTR configurations per view (mm, rad)
    pa10 : list of (m_i, 6) arrays -- PA-10 configurations per view (rad)
    reasons : list of str -- why view i is unreachable ('' if it is reachable)

    Every combination of a UTR and a PA-10 solution of a view realises it (the two robots are
    independent), so view i has ``k_i * m_i`` pairs.
    """

    utr: list
    pa10: list
    reasons: list

    @property
    def n_views(self) -> int:
        return len(self.utr)

    @property
    def reachable(self) -> np.ndarray:
        """Boolean ``(n_views,)``: the view has at least one pair."""
        return np.array([len(a) > 0 and len(b) > 0 for a, b in zip(self.utr, self.pa10)])

    @property
    def n_pairs(self) -> np.ndarray:
        return np.array([len(a) * len(b) for a, b in zip(self.utr, self.pa10)])

    def pairs(self, view: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """All ``(q_utr, q_pa10)`` pairs of one view."""
        return [(a, b) for a in self.utr[view] for b in self.pa10[view]]

    @property
    def unreachable(self) -> list[tuple[int, str]]:
        """``(view index, reason)`` for every unreachable view."""
        return [(i, r) for i, r in enumerate(self.reasons) if r]

    def first_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """The first pair of every view: ``(n, 5)`` and ``(n, 6)``; NaN rows for unreachable views."""
        qu = np.full((self.n_views, 5), np.nan)
        qp = np.full((self.n_views, 6), np.nan)
        for i, (a, b) in enumerate(zip(self.utr, self.pa10)):
            if len(a) and len(b):
                qu[i], qp[i] = a[0], b[0]
        return qu, qp


def solve_poses(source_poses, detector_poses, placement: RoomPlacement | None = None, *, turns: str = "nearest",
                theta3_hint: float = 0.0, pa10_ref=None) -> ViewSolutions:
    """All (UTR, PA-10) configuration pairs that put the focal spot and the detector at given poses.

    Parameters
    ----------
    source_poses : (N, 4, 4) or (N, 3)
        World poses of the focal spot (mm); only the position is used (the UTR points the
        central ray at the detector centre itself).
    detector_poses : (N, 4, 4)
        World poses of the detector (mm): origin at its centre, x axis along ``u`` (columns),
        y axis along ``v`` (rows), z axis ``u x v`` towards the source (as
        ``cbct.Geometry.to_poses`` returns them).
    placement, turns, theta3_hint, pa10_ref : see :func:`solve_view_arrays`.

    Returns
    -------
    ViewSolutions; unreachable views have a reason such as the robot, the joint and its limit.
    """
    S = np.asarray(source_poses, dtype=np.float64)
    D = np.asarray(detector_poses, dtype=np.float64)
    if S.ndim == 2 and S.shape[1] == 3:
        src = S
    elif S.ndim == 3 and S.shape[1:] == (4, 4):
        src = S[:, :3, 3]
    else:
        raise ValueError(f"source_poses: expected shape (N, 4, 4) or (N, 3), got {S.shape}")
    if D.ndim != 3 or D.shape[1:] != (4, 4) or D.shape[0] != src.shape[0]:
        raise ValueError(f"detector_poses: expected shape ({src.shape[0]}, 4, 4), got {D.shape}")
    return solve_view_arrays(src, D[:, :3, 3], D[:, :3, 0], D[:, :3, 1], placement, turns=turns,
                             theta3_hint=theta3_hint, pa10_ref=pa10_ref)


def solve_views(geometry, placement: RoomPlacement | None = None, *, turns: str = "nearest",
                theta3_hint: float = 0.0, pa10_ref=None) -> ViewSolutions:
    """:func:`solve_view_arrays` for a ``cbct.Geometry`` (or anything with ``source``, ``detector``,
    ``u`` and ``v`` arrays of shape ``(n, 3)``, mm); kept for callers holding a geometry."""
    if not all(hasattr(geometry, name) for name in ("source", "detector", "u", "v")):
        raise ValueError(f"geometry: expected a cbct.Geometry, got {type(geometry).__name__}")
    return solve_view_arrays(geometry.source, geometry.detector, geometry.u, geometry.v, placement,
                             turns=turns, theta3_hint=theta3_hint, pa10_ref=pa10_ref)


def solve_view_arrays(source, detector, u, v, placement: RoomPlacement | None = None, *, turns: str = "nearest",
                      theta3_hint: float = 0.0, pa10_ref=None) -> ViewSolutions:
    """All (UTR, PA-10) configuration pairs that realise each view given as arrays.

    Parameters
    ----------
    source, detector, u, v : (n, 3) arrays
        Focal spots, detector centres and detector axes (columns, rows) in the world (mm).
    placement : RoomPlacement, optional
        Robot bases and mounts; default :func:`default_placement`.
    turns : {"nearest", "all"}
        How revolute angles are chosen modulo 2 pi (see :func:`robots.ik.select_turns`).
    theta3_hint : float
        UTR azimuth (rad) used when the central ray is vertical (azimuth free).
    pa10_ref : (6,), optional
        PA-10 reference configuration (rad) for turn choice and singular poses.

    Returns
    -------
    ViewSolutions; unreachable views have a reason such as the robot, the joint and its limit.
    """
    source, detector, u, v = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (source, detector, u, v))
    placement = default_placement() if placement is None else placement
    utr, pa10 = placement.utr(), placement.pa10()
    n = source.shape[0]
    utr_sols = utr.ik_batch(source, detector, theta3_hint=theta3_hint, turns=turns)

    uh = u / np.linalg.norm(u, axis=1)[:, None]
    vh = v / np.linalg.norm(v, axis=1)[:, None]
    skew = np.abs(np.einsum("ij,ij->i", uh, vh))
    w = np.cross(uh, vh)
    facing = np.einsum("ij,ij->i", source - detector, w)
    ok = (skew <= 1e-6) & (facing > 0)
    pa10_q = [np.zeros((0, 6)) for _ in range(n)]
    pa10_reason = [""] * n
    for i in np.flatnonzero(~ok):
        pa10_reason[i] = ("PA-10: detector axes u and v are not perpendicular" if skew[i] > 1e-6 else
                          "PA-10: detector faces away from the source (u x v must point towards the source)")
    idx = np.flatnonzero(ok)
    if idx.size:
        poses = np.zeros((idx.size, 4, 4))
        poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = uh[idx], vh[idx], w[idx] / np.linalg.norm(w[idx], axis=1)[:, None]
        poses[:, :3, 3], poses[:, 3, 3] = detector[idx], 1.0
        for i, res in zip(idx, pa10.ik_batch(poses, turns=turns, q_ref=pa10_ref)):
            pa10_q[i], pa10_reason[i] = res.q, res.reason
    reasons = []
    for i in range(n):
        parts = [r for r in (utr_sols[i].reason, pa10_reason[i]) if r]
        reasons.append("; ".join(parts))
    return ViewSolutions([s.q for s in utr_sols], pa10_q, reasons)


def realised_poses(q_utr, q_pa10, placement: RoomPlacement | None = None, utr_chain=None, pa10_chain=None):
    """Forward kinematics of both robots: the poses they put the focal spot and the detector at.

    ``q_utr`` (N, 5), ``q_pa10`` (N, 6), within the joint limits (else ``ValueError``).
    ``utr_chain``/``pa10_chain`` override the placed nominal chains (e.g. with perturbed ones);
    they must include base and tool as :meth:`RoomPlacement.utr` does.

    Returns
    -------
    source_poses : (N, 4, 4) -- the UTR's tool frame (origin: the focal spot; mm)
    detector_poses : (N, 4, 4) -- the PA-10's tool frame: detector centre, x = u, y = v,
        z = u x v towards the source (``cbct.Geometry.from_poses`` turns the pair into views)
    """
    placement = default_placement() if placement is None else placement
    uc = placement.utr().chain if utr_chain is None else utr_chain
    pc = placement.pa10().chain if pa10_chain is None else pa10_chain
    qu = np.atleast_2d(uc.check_configuration(q_utr, "q_utr", enforce_limits=True))
    qp = np.atleast_2d(pc.check_configuration(q_pa10, "q_pa10", enforce_limits=True))
    if qu.shape[0] != qp.shape[0]:
        raise ValueError(f"q_pa10: expected {qu.shape[0]} configurations to match q_utr, got {qp.shape[0]}")
    return uc.fk(qu), pc.fk(qp)


def __getattr__(name):
    # `robots.views.realised_geometry` (removed) says what replaces it
    from . import _REMOVED

    if name in _REMOVED:
        raise AttributeError(f"robots.views.{name} was removed: {_REMOVED[name]}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
