"""The 5-DOF under-table robot (UTR) that carries the X-ray source (dissertation chapter 2).

Nominal model: Table 2-3 read as a standard DH table (as the dissertation's chapter 2 gives it), prismatic variables added
to ``d`` and revolute ones to ``theta``, the 500 mm home-switch offset of joint 4 added to ``d``.
Table 2-3 writes its angles as ``-pi/2`` in a "deg" column: they are radians.  Worked out
(see the tests), in the chain's base frame:

* S1 (joint 1, prismatic) moves along base z, S2 (joint 2) along base x -- the X-Y stage;
* theta3 (joint 3) turns the 200 mm arm about base y, the vertical -- the rotary stage;
* S4 (joint 4, prismatic) moves along base y (vertical) with a 500 mm home offset;
* theta5 (joint 5) tilts the tube about a horizontal axis perpendicular to the arm -- the tube
  elevation; its axis passes 75 mm (``d5``) from the S4 axis;
* at q = 0 the frame-5 origin sits at (75, 500, 200) mm.

The **tube**: the focal spot is the tool point, by default the frame-5 origin (on the theta5
axis, so tilting the tube does not move it -- the dissertation's remark that tube orientation
does not matter "as long as the focal point ... is on the axis of rotation"), optionally offset
by ``focal_spot_mm`` (given in frame 5).  The central ray is the frame-5 x axis: at theta5 = 0 it
is horizontal along the arm, at theta5 = pi/2 it points straight up (base +y), so theta5 is the
elevation and theta3 the azimuth of eqs. 2.3-2.4.

**Joint limits** are not tabulated in the dissertation; the defaults (:data:`UTR_DEFAULT_LIMITS`)
are chosen to be consistent with its workspace: an X-Y stage of +-500 mm that fits under the
table, a rotary stage of +-180 deg, a vertical stage of 0..800 mm above the home switch (the
source can "extend above the operating table for lateral view imaging"), and a tube elevation
from -30 deg to 210 deg (symmetric about vertical, so both IK branches share the same range).
All are configurable.

**Inverse kinematics** (eqs. 2.2-2.7): the central ray direction fixes theta5 (elevation) and
theta3 (azimuth) -- two branches, (theta3, theta5) and (theta3 + pi, pi - theta5) -- and the
three prismatic joints, which translate along the three base axes, then place the focal spot
exactly (a 3x3 linear solve, which is eqs. 2.5-2.7 for the general tube offset).
"""

from __future__ import annotations

import numpy as np

from .chain import DHChain, homogeneous
from .ik import IKSolutions, select_turns

__all__ = [
    "UTR",
    "UTR_TABLE_2_3",
    "UTR_JOINT_TYPES",
    "UTR_JOINT_OFFSETS",
    "UTR_DEFAULT_LIMITS",
    "UTR_ENCODER_STEP",
    "utr_chain",
]

_PI = np.pi

#: Table 2-3 as standard DH rows (theta [rad], d [mm], a [mm], alpha [rad]).
UTR_TABLE_2_3 = np.array(
    [
        [-_PI / 2, 0.0, 0.0, -_PI / 2],
        [-_PI / 2, 0.0, 0.0, _PI / 2],
        [0.0, 0.0, 200.0, 0.0],
        [0.0, 0.0, 0.0, _PI / 2],
        [0.0, -75.0, 0.0, -_PI / 2],
    ]
)
UTR_JOINT_TYPES = "PPRPR"
#: Offsets from the home switches (Table 2-3, last column): joint 4 sits 500 mm up (mm / rad).
UTR_JOINT_OFFSETS = np.array([0.0, 0.0, 0.0, 500.0, 0.0])
UTR_JOINT_NAMES = ("S1", "S2", "theta3", "S4", "theta5")
#: Default joint limits (mm, rad); see the module docstring for the reasoning.
UTR_DEFAULT_LIMITS = np.array(
    [
        [-500.0, 500.0],
        [-500.0, 500.0],
        [-_PI, _PI],
        [0.0, 800.0],
        [-_PI / 6, 7 * _PI / 6],
    ]
)
#: Motor step / encoder resolution per joint (section 2, Experimental Setup): 0.005 mm per step on
#: the linear stages, 0.0025 deg per step on the rotary stage, 0.18 deg per step on the
#: direct-drive tube axis (mm / rad).
UTR_ENCODER_STEP = np.array([0.005, 0.005, np.deg2rad(0.0025), 0.005, np.deg2rad(0.18)])


def utr_chain(base=None, focal_spot_mm=None, limits=None) -> DHChain:
    """The nominal UTR chain (Table 2-3); ``base`` is world <- UTR base (4x4), ``focal_spot_mm``
    the focal spot in frame 5 (mm, default the frame origin), ``limits`` (5, 2)."""
    tool = homogeneous(translation=np.zeros(3) if focal_spot_mm is None else focal_spot_mm)
    return DHChain(
        UTR_TABLE_2_3,
        UTR_JOINT_TYPES,
        UTR_JOINT_OFFSETS,
        UTR_DEFAULT_LIMITS if limits is None else limits,
        base=base,
        tool=tool,
        name="UTR",
        joint_names=UTR_JOINT_NAMES,
    )


class UTR:
    """The under-table robot: nominal chain, tube model and closed-form pointing IK.

    Parameters
    ----------
    base : (4, 4), optional
        World <- UTR base frame (mm).  Default identity (world = base frame).
    focal_spot_mm : (3,), optional
        Focal spot in frame 5 (mm).  Default ``(0, 0, 0)``: on the tube-tilt axis.
    limits : (5, 2), optional
        Joint limits (mm, rad); default :data:`UTR_DEFAULT_LIMITS`.
    """

    def __init__(self, base=None, focal_spot_mm=None, limits=None):
        fs = np.zeros(3) if focal_spot_mm is None else np.asarray(focal_spot_mm, dtype=np.float64)
        if fs.shape != (3,) or not np.all(np.isfinite(fs)):
            raise ValueError(f"focal_spot_mm: expected 3 finite values (mm), got {focal_spot_mm!r}")
        self.chain = utr_chain(base, fs, limits)
        self.focal_spot_mm = fs

    @property
    def limits(self) -> np.ndarray:
        return self.chain.limits

    def fk(self, q) -> np.ndarray:
        """World pose(s) of the tube frame: origin = focal spot, x axis = central ray."""
        return self.chain.fk(q)

    def tube(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Focal spot position(s) (mm) and unit central-ray direction(s) in world axes."""
        T = self.fk(q)
        return T[..., :3, 3], T[..., :3, 0]

    def ik(self, source_mm, target_mm, *, theta3_hint: float = 0.0, turns: str = "nearest", q_ref=None) -> IKSolutions:
        """Configurations that put the focal spot at ``source_mm`` with the central ray towards ``target_mm``.

        ``source_mm``, ``target_mm``: world points (mm), e.g. the view's source and detector
        centre.  Two solutions in general (the two azimuth/elevation branches), fewer when joint
        limits exclude one.  When the ray is vertical the azimuth is free: ``theta3_hint`` (rad)
        picks it (and ``theta3_hint + pi``).  ``turns``/``q_ref``: see :func:`robots.ik.select_turns`.
        """
        return self.ik_batch(np.reshape(source_mm, (1, 3)), np.reshape(target_mm, (1, 3)),
                             theta3_hint=theta3_hint, turns=turns, q_ref=q_ref)[0]

    def ik_batch(self, sources_mm, targets_mm, *, theta3_hint: float = 0.0, turns: str = "nearest", q_ref=None) -> list[IKSolutions]:
        """:meth:`ik` for ``(N, 3)`` sources and targets; returns N :class:`IKSolutions`."""
        s = np.asarray(sources_mm, dtype=np.float64)
        t = np.asarray(targets_mm, dtype=np.float64)
        for name, arr in (("source_mm", s), ("target_mm", t)):
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: contains non-finite values (NaN or Inf)")
        if s.shape != t.shape:
            raise ValueError(f"target_mm: expected the shape of source_mm {s.shape}, got {t.shape}")
        ray = t - s
        length = np.linalg.norm(ray, axis=1)
        if np.any(~(length > 1e-9)):
            raise ValueError("target_mm: coincides with source_mm, the central ray direction is undefined")
        return self._solve(s, ray / length[:, None], float(theta3_hint), turns, q_ref)

    def _solve(self, source, ray, theta3_hint, turns, q_ref) -> list[IKSolutions]:
        chain = self.chain
        rb = ray @ chain.base[:3, :3]  # ray direction in base axes: R^T r
        n = source.shape[0]
        horiz = np.hypot(rb[:, 0], rb[:, 2])
        vertical = horiz < 1e-12
        # x5 = c5 (s3, 0, c3) + s5 (0, 1, 0) in base axes (module docstring): eqs. 2.3-2.4
        th3a = np.where(vertical, theta3_hint, np.arctan2(rb[:, 0], rb[:, 2]))
        th5a = np.arctan2(rb[:, 1], horiz)
        th3b = th3a + np.pi
        th5b = np.arctan2(rb[:, 1], -horiz)
        cands = np.zeros((n, 2, 5))
        cands[:, 0, 2], cands[:, 0, 4] = th3a, th5a
        cands[:, 1, 2], cands[:, 1, 4] = th3b, th5b
        # With the revolute joints fixed, the focal spot is affine in the prismatic joints
        # (they translate along base z, x and y): solve for them exactly (eqs. 2.5-2.7).
        flat = cands.reshape(-1, 5)
        p0 = chain.tool_positions(flat)
        J = chain.jacobian(flat)[:, :3, [0, 1, 3]]
        rhs = np.repeat(source, 2, axis=0) - p0
        flat[:, [0, 1, 3]] = np.linalg.solve(J, rhs[:, :, None])[:, :, 0]
        out = []
        for i in range(n):  # per view: limit checks and turn selection
            res = select_turns(chain, flat[2 * i : 2 * i + 2], turns, q_ref)
            if not res.reachable:
                res = IKSolutions(res.q, "UTR: " + res.reason)
            out.append(res)
        return out
