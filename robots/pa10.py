"""The Mitsubishi PA-10-6CE arm that carries the flat-panel detector.

DH table (standard DH, mm / rad)::

    joint   theta            d     a     alpha
      1     q1               317   0     -pi/2
      2     q2 - pi/2        0     450    0
      3     q3 + pi/2        0     0     +pi/2
      4     q4               480   0     -pi/2
      5     q5               0     0     +pi/2
      6     q6               70    0      0

Sources: the link lengths (base to shoulder 317 mm, upper arm 450 mm, forearm 480 mm,
wrist to flange 70 mm) are those of the PA-10 in Mitsubishi Heavy Industries' PA-10 manual and
of the published kinematic models, e.g. N. A. Bompos, P. K. Artemiadis, A. S. Oikonomopoulos,
K. J. Kyriakopoulos, "Modeling, full identification and control of the Mitsubishi PA-10 robot
arm", IEEE/ASME AIM 2007 (standard DH table), and the open-source LAAS-CNRS ``libmove3d``
model (``pa10Const.h``: A2 = 0.450, R4 = 0.480, base height 0.317, flange 0.070 m).  The sign of
alpha and the theta offsets are our choice of frames, fixed so that q = 0 is the PA-10's upright
home pose (the flange 1317 mm straight above the base) -- different papers choose differently.
Joint limits are the PA-10-6CE's (the manufacturer's specification): +-177, +-91, +-137, +-255, +-165, +-360 deg.

The wrist is spherical (joints 4-6 meet at the wrist centre, 70 mm behind the flange) and the
arm has no shoulder or elbow offset, so the inverse kinematics is analytic (Pieper; the
dissertation uses Crane's analytic method): theta1 from the wrist centre (2 branches),
the elbow by the law of cosines (2), the wrist as a ZYZ Euler triple (2) -- up to 8 solutions.
Singularities: wrist centre on the joint-1 axis (theta1 free), full stretch (one elbow
solution), theta5 = 0 (joints 4 and 6 aligned, only theta4 + theta6 fixed).  In the free cases
the hint ``q_ref`` fixes the free angle.
"""

from __future__ import annotations

import numpy as np

from .chain import DHChain
from .ik import IKSolutions, select_turns

__all__ = ["PA10", "PA10_DH_TABLE", "PA10_DEFAULT_LIMITS", "PA10_ENCODER_STEP", "pa10_chain"]

_PI = np.pi
D1, A2, D4, D6 = 317.0, 450.0, 480.0, 70.0

PA10_DH_TABLE = np.array(
    [
        [0.0, D1, 0.0, -_PI / 2],
        [-_PI / 2, 0.0, A2, 0.0],
        [_PI / 2, 0.0, 0.0, _PI / 2],
        [0.0, D4, 0.0, -_PI / 2],
        [0.0, 0.0, 0.0, _PI / 2],
        [0.0, D6, 0.0, 0.0],
    ]
)
PA10_JOINT_NAMES = ("S1", "S2", "E1", "E2", "W1", "W2")
PA10_DEFAULT_LIMITS = np.deg2rad([[-177, 177], [-91, 91], [-137, 137], [-255, 255], [-165, 165], [-360, 360]])
#: Encoder resolution used for the robot-derived error model (rad per count).  Not given in the
#: dissertation; the UTR's rotary-stage value 0.0025 deg is used as a stand-in (configurable).
PA10_ENCODER_STEP = np.full(6, np.deg2rad(0.0025))


def pa10_chain(base=None, tool=None, limits=None) -> DHChain:
    """The PA-10-6CE chain; ``base`` world <- PA-10 base, ``tool`` flange <- tool (4x4, mm)."""
    # the DHChain call as robots.utr.utr_chain's: each robot's chain names its own table and limits
    return DHChain(
        PA10_DH_TABLE,
        "RRRRRR",
        np.zeros(6),
        PA10_DEFAULT_LIMITS if limits is None else limits,
        base=base,
        tool=tool,
        name="PA-10",
        joint_names=PA10_JOINT_NAMES,
    )


class PA10:
    """PA-10-6CE: nominal chain and analytic IK.

    Parameters
    ----------
    base : (4, 4), optional
        World <- PA-10 base frame (mm); default identity.
    tool : (4, 4), optional
        Flange <- tool frame (mm), e.g. the detector mount; default identity.
    limits : (6, 2), optional
        Joint limits (rad); default :data:`PA10_DEFAULT_LIMITS`.
    """

    def __init__(self, base=None, tool=None, limits=None):
        self.chain = pa10_chain(base, tool, limits)

    @property
    def limits(self) -> np.ndarray:
        return self.chain.limits

    def fk(self, q) -> np.ndarray:
        """World pose(s) of the tool frame, ``(4, 4)`` or ``(N, 4, 4)``."""
        return self.chain.fk(q)

    def ik(self, pose, *, turns: str = "nearest", q_ref=None) -> IKSolutions:
        """All joint solutions (up to 8 with ``turns="nearest"``) placing the tool at ``pose`` (4x4, world, mm).

        An unreachable pose gives an empty result whose ``reason`` says why (wrist centre out
        of reach, or every candidate outside the joint limits).  ``q_ref`` (rad) picks the
        2 pi-equivalents (``turns="nearest"``) and the free angle at singular poses.
        """
        return self.ik_batch(np.reshape(pose, (1, 4, 4)), turns=turns, q_ref=q_ref)[0]

    def ik_batch(self, poses, *, turns: str = "nearest", q_ref=None) -> list[IKSolutions]:
        """:meth:`ik` for ``(N, 4, 4)`` poses."""
        T = np.asarray(poses, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"pose: expected shape (N, 4, 4), got {T.shape}")
        if not np.all(np.isfinite(T)):
            raise ValueError("pose: contains non-finite values (NaN or Inf)")
        R = T[:, :3, :3]
        if not np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-6) or np.any(np.linalg.det(R) < 0):
            raise ValueError("pose: rotation block is not a proper rotation matrix")
        ref = np.zeros(6) if q_ref is None else self.chain.check_configuration(q_ref, "q_ref")
        chain = self.chain
        # flange pose in the base frame: base^-1 . T . tool^-1
        F = np.linalg.inv(chain.base) @ T @ np.linalg.inv(chain.tool)
        Rf, pf = F[:, :3, :3], F[:, :3, 3]
        w = pf - D6 * Rf[:, :, 2]  # wrist centre
        n = T.shape[0]
        rho = np.hypot(w[:, 0], w[:, 1])
        on_axis = rho < 1e-9
        th1 = np.where(on_axis, ref[0], np.arctan2(w[:, 1], w[:, 0]))
        height = w[:, 2] - D1
        dist2 = rho**2 + height**2
        c3 = (dist2 - A2**2 - D4**2) / (2 * A2 * D4)
        reach_ok = np.abs(c3) <= 1 + 1e-12
        c3 = np.clip(c3, -1.0, 1.0)
        th3_abs = np.arccos(c3)

        cands = np.full((n, 8, 6), np.nan)
        k = 0
        for shoulder in (0, 1):  # 2 x 2 x 2 branches, each vectorised over poses
            t1 = th1 + shoulder * np.pi
            x1 = np.where(shoulder, -rho, rho)  # wrist-centre coordinate along x1 (= horizontal reach)
            for elbow in (1, -1):
                t3 = elbow * th3_abs
                A = A2 + D4 * np.cos(t3)
                B = D4 * np.sin(t3)
                t2 = np.arctan2(x1, height) - np.arctan2(B, A)
                q123 = np.zeros((n, 6))
                q123[:, 0], q123[:, 1], q123[:, 2] = t1, t2, t3
                F3 = chain.replace(base=np.eye(4), tool=np.eye(4)).frames(q123)[:, 3]
                R36 = np.swapaxes(F3[:, :3, :3], 1, 2) @ Rf  # = Rz(q4) Ry(q5) Rz(q6)
                s5 = np.hypot(R36[:, 0, 2], R36[:, 1, 2])
                for wrist in (1, -1):
                    t5 = np.arctan2(wrist * s5, R36[:, 2, 2])
                    singular = s5 < 1e-9
                    t4 = np.where(singular, ref[3], np.arctan2(wrist * R36[:, 1, 2], wrist * R36[:, 0, 2]))
                    t6 = np.arctan2(wrist * R36[:, 2, 1], -wrist * R36[:, 2, 0])
                    # aligned wrist: R36 = Rz(q4 + q6) (q5 = 0) or Rz(q4 - q6) Ry(pi) (q5 = pi)
                    phi = np.arctan2(R36[:, 1, 0], R36[:, 0, 0])
                    phi_flip = np.arctan2(-R36[:, 0, 1], -R36[:, 0, 0])
                    t6_sing = np.where(R36[:, 2, 2] > 0, phi - t4, t4 - phi_flip)
                    t6 = np.where(singular, t6_sing, t6)
                    c = q123.copy()
                    c[:, 3], c[:, 4], c[:, 5] = t4, t5, t6
                    cands[:, k] = c
                    k += 1
        out = []
        for i in range(n):  # per pose: reachability, limits and turns
            if not reach_ok[i]:
                d = float(np.sqrt(dist2[i]))
                out.append(IKSolutions(np.zeros((0, 6)), (
                    f"PA-10: out of reach, wrist centre {d:.1f} mm from the shoulder "
                    f"(reachable {abs(A2 - D4):.0f} to {A2 + D4:.0f} mm)")))
                continue
            res = select_turns(chain, cands[i], turns, ref)
            if not res.reachable:
                res = IKSolutions(res.q, "PA-10: " + res.reason)
            out.append(res)
        return out
