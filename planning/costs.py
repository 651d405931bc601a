"""Move-time cost model for view ordering (dissertation chapter 4).

The cost of moving between two views is the time of a *synchronised rest-to-rest* move between
their joint configurations: every joint runs a trapezoidal velocity profile (triangular when it
cannot reach its velocity limit), and all joints are stretched to finish together, so the
slowest joint decides. For one joint travelling ``D`` with velocity limit ``v`` and acceleration
limit ``a``::

    T = D / v + v / a      if D >= v**2 / a      (trapezoid: cruise phase reached)
    T = 2 * sqrt(D / a)    otherwise             (triangle)

With an additional jerk limit ``j`` the profile is the usual seven-segment S-curve
(:func:`joint_move_time` with ``jerk=``).

Joint configurations are rows of an ``(n, n_joints)`` array in the robots' joint units:
millimetres for prismatic joints and radians for revolute ones. Limit tables are ``(n_joints, 2)``
arrays of ``(v_max, a_max)`` in mm/s, mm/s² or rad/s, rad/s². For the two robots together, put
the UTR's 5 joints and the PA-10's 6 side by side (:data:`BOTH_LIMITS`): the move then ends when
the slowest joint of either robot arrives.

Each single-joint time is a concave, increasing function of the distance that is 0 at 0, so the
move time is symmetric and satisfies the triangle inequality (it is a metric on configurations).
"""

from __future__ import annotations

import numpy as np

# the robots' joint limits are the one definition of where each robot can go
from robots.pa10 import PA10_DEFAULT_LIMITS
from robots.utr import UTR_DEFAULT_LIMITS

__all__ = [
    "UTR_LIMITS",
    "PA10_LIMITS",
    "BOTH_LIMITS",
    "UTR_JOINT_RANGES",
    "UTR_IMAGING_HALF_WIDTHS",
    "PA10_JOINT_RANGES",
    "PROHIBITED",
    "FIGURE_4_3_COSTS",
    "joint_move_time",
    "move_time",
    "move_time_matrix",
    "random_configurations",
]

_DEG = np.pi / 180.0

#: UTR joint limits for path planning, dissertation Table 4-3 (chosen so that 50 % of the
#: stepper torque is never exceeded). Rows: S1 (mm), S2 (mm), θ3 (rad), S4 (mm), θ5 (rad);
#: columns: velocity limit (mm/s or rad/s), acceleration limit (mm/s² or rad/s²).
UTR_LIMITS = np.array(
    [
        [150.0, 500.0],
        [150.0, 500.0],
        [45.0 * _DEG, 135.0 * _DEG],
        [100.0, 100.0],
        [30.0 * _DEG, 100.0 * _DEG],
    ]
)

#: PA-10-6CE joint limits (rad/s, rad/s²), rows S1, S2, E1, E2, W1, W2. Velocities are
#: Mitsubishi's published maximum joint speeds (57, 57, 114, 360, 360, 360 °/s); the
#: acceleration limits are not published, so the default lets each joint reach full speed in
#: 0.5 s (a = 2 v). These are documented defaults: pass your own table for a real cell.
PA10_LIMITS = np.array(
    [[v * _DEG, 2.0 * v * _DEG] for v in (57.0, 57.0, 114.0, 360.0, 360.0, 360.0)]
)

#: UTR (5 joints) and PA-10 (6 joints) together: configurations are ``[q_utr, q_pa10]``.
BOTH_LIMITS = np.vstack([UTR_LIMITS, PA10_LIMITS])

#: Half-widths of the UTR's *imaging workspace*, the box random views are drawn from (ch. 2
#: Methods: "views [that] cover the robot's workspace that would be used during the collection of
#: x-ray images", each joint sampled uniformly). Rows as :data:`UTR_LIMITS`: 150 mm on the X and
#: Y stages, 90° on the rotary stage, 150 mm on the vertical stage, 45° of tube elevation (mm,
#: rad). The dissertation lists no strokes; these widths make a move between two random views
#: take 2.4 s on average (0.4–4.3 s), between the 2.05 s mean of Figure 4-3's entries and the
#: 2.8 s per move of Table 4-4's random order. Move times depend only on joint differences, so
#: the widths alone set these statistics; where the box sits is the robot's business (below).
UTR_IMAGING_HALF_WIDTHS = np.array([150.0, 150.0, 90.0 * _DEG, 150.0, 45.0 * _DEG])

#: The dissertation's Figure 4-3 cost matrix: move times (s) between 10 views, 99999 on the
#: diagonal as printed there (the tests and benchmarks solve it; its entries average 2.05 s).
FIGURE_4_3_COSTS = np.array(
    [
        [99999, 1.941, 1.725, 1.288, 2.173, 1.983, 1.124, 1.508, 1.930, 2.813],
        [1.941, 99999, 2.484, 1.774, 0.963, 1.068, 1.865, 1.773, 2.225, 2.041],
        [1.725, 2.484, 99999, 2.668, 2.201, 3.219, 1.055, 1.044, 1.185, 4.192],
        [1.288, 1.774, 2.668, 99999, 2.018, 1.819, 2.049, 1.957, 2.409, 1.858],
        [2.173, 0.963, 2.201, 2.018, 99999, 1.352, 1.866, 1.556, 1.942, 2.325],
        [1.983, 1.068, 3.219, 1.819, 1.352, 99999, 2.601, 2.508, 2.960, 2.036],
        [1.124, 1.865, 1.055, 2.049, 1.866, 2.601, 99999, 1.031, 1.586, 3.574],
        [1.508, 1.773, 1.044, 1.957, 1.556, 2.508, 1.031, 99999, 1.206, 3.481],
        [1.930, 2.225, 1.185, 2.409, 1.942, 2.960, 1.586, 1.206, 99999, 3.933],
        [2.813, 2.041, 4.192, 1.858, 2.325, 2.036, 3.574, 3.481, 3.933, 99999],
    ]
)
FIGURE_4_3_COSTS.setflags(write=False)


def _imaging_ranges():
    # One source of truth for where the UTR can go: robots.utr.UTR_DEFAULT_LIMITS. The imaging
    # box is centred in those limits (θ5 about 90°, the tube pointing straight up at the table;
    # S4 about 400 mm) and clipped to them, so every random view is a pose the robot can take.
    centre = UTR_DEFAULT_LIMITS.mean(axis=1)
    lo = np.maximum(centre - UTR_IMAGING_HALF_WIDTHS, UTR_DEFAULT_LIMITS[:, 0])
    hi = np.minimum(centre + UTR_IMAGING_HALF_WIDTHS, UTR_DEFAULT_LIMITS[:, 1])
    return np.stack([lo, hi], axis=1)


#: UTR joint ranges ``(low, high)`` for random views (mm, rad; rows as :data:`UTR_LIMITS`): the
#: box of :data:`UTR_IMAGING_HALF_WIDTHS` centred inside the robot's joint limits
#: :data:`robots.utr.UTR_DEFAULT_LIMITS` — S1, S2 ±150 mm, θ3 ±90°, S4 250–550 mm, θ5 45°–135°.
UTR_JOINT_RANGES = _imaging_ranges()

#: PA-10-6CE joint ranges ``(low, high)`` in rad: the robot's limits
#: :data:`robots.pa10.PA10_DEFAULT_LIMITS` (±177°, ±91°, ±137°, ±255°, ±165°, ±360°, the PA-10-6CE's limits).
PA10_JOINT_RANGES = np.array(PA10_DEFAULT_LIMITS, dtype=float)

#: The dissertation's diagonal marker for a prohibited move (a view to itself), in seconds.
PROHIBITED = 99999.0


def _limits_array(limits, name="limits") -> np.ndarray:
    arr = np.asarray(limits, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name}: expected an (n_joints, 2) array of (v_max, a_max), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name}: velocity and acceleration limits must be finite and > 0")
    return arr


def _jerk_array(jerk, n_joints: int):
    if jerk is None:
        return None
    arr = np.broadcast_to(np.asarray(jerk, dtype=float), (n_joints,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError("jerk: jerk limits must be finite and > 0 (or None for no jerk limit)")
    return arr


def joint_move_time(distance, v_max, a_max, jerk=None):
    """Time (s) of a rest-to-rest move of one joint over ``distance``.

    Parameters
    ----------
    distance : array_like
        Travel in the joint's unit (mm or rad); the sign is ignored.
    v_max, a_max : float or array_like
        Velocity (unit/s) and acceleration (unit/s²) limits, broadcast against ``distance``.
    jerk : float or array_like, optional
        Jerk limit (unit/s³). ``None`` gives the trapezoidal/triangular profile
        ``T = D/v + v/a`` (``D >= v²/a``) or ``2·sqrt(D/a)``; a value gives the seven-segment
        S-curve time, which tends to the trapezoid time as ``jerk`` grows.

    Returns
    -------
    numpy.ndarray
        Move times in seconds, the broadcast shape of the inputs.
    """
    d = np.abs(np.asarray(distance, dtype=float))
    v = np.asarray(v_max, dtype=float)
    a = np.asarray(a_max, dtype=float)
    if jerk is None:
        cruise = d >= v * v / a
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(cruise, d / v + v / a, 2.0 * np.sqrt(d / a))
        return t
    j = np.asarray(jerk, dtype=float)
    # Seven-segment profile. Reaching speed v takes t_acc = v/a + a/j when the acceleration
    # limit is reached on the way (v >= a²/j), else 2·sqrt(v/j); accelerating to v and back
    # covers v·t_acc.
    a_reached = v * j >= a * a
    t_acc = np.where(a_reached, v / a + a / j, 2.0 * np.sqrt(v / j))
    d_full = v * t_acc
    t_cruise = d / v + t_acc
    # Peak speed below v: with a reached (d >= 2a³/j²) the peak speed w solves
    # d = w²/a + w·a/j; otherwise the profile is pure jerk, d = 2 j (T/4)³.
    w = 0.5 * (-a * a / j + np.sqrt((a * a / j) ** 2 + 4.0 * d * a))
    t_a_peak = 2.0 * (w / a + a / j)
    t_jerk_only = 4.0 * np.cbrt(d / (2.0 * j))
    t_short = np.where(d >= 2.0 * a**3 / (j * j), t_a_peak, t_jerk_only)
    return np.where(d >= d_full, t_cruise, t_short)


def move_time(q_from, q_to, limits=UTR_LIMITS, jerk=None):
    """Time (s) of the synchronised rest-to-rest move between joint configurations.

    Parameters
    ----------
    q_from, q_to : array_like, shape (..., n_joints)
        Joint configurations (mm for prismatic, rad for revolute joints), broadcast together.
    limits : array_like, shape (n_joints, 2)
        ``(v_max, a_max)`` per joint; default :data:`UTR_LIMITS` (Table 4-3).
    jerk : float or array_like (n_joints,), optional
        Jerk limits for S-curve times; ``None`` for trapezoidal profiles.

    Returns
    -------
    numpy.ndarray, shape (...)
        The slowest joint's time for each pair.
    """
    lim = _limits_array(limits)
    a = np.asarray(q_from, dtype=float)
    b = np.asarray(q_to, dtype=float)
    if a.shape[-1:] != (lim.shape[0],) or b.shape[-1:] != (lim.shape[0],):
        raise ValueError(
            f"q_from/q_to: expected configurations with {lim.shape[0]} joints (the rows of limits), "
            f"got shapes {a.shape} and {b.shape}"
        )
    jk = _jerk_array(jerk, lim.shape[0])
    t = joint_move_time(a - b, lim[:, 0], lim[:, 1], jk)
    return t.max(axis=-1)


def move_time_matrix(configs, limits=UTR_LIMITS, configs_to=None, jerk=None, diagonal=0.0,
                     block_rows: int = 256):
    """Full matrix of synchronised move times between joint configurations.

    Parameters
    ----------
    configs : array_like, shape (n, n_joints)
        One joint configuration per row (mm, rad).
    limits : array_like, shape (n_joints, 2)
        ``(v_max, a_max)`` per joint; default :data:`UTR_LIMITS`. Use :data:`BOTH_LIMITS` for
        ``[UTR, PA-10]`` configurations.
    configs_to : array_like, shape (m, n_joints), optional
        Destination configurations; default ``configs`` (square matrix).
    jerk : float or array_like (n_joints,), optional
        Jerk limits for S-curve times.
    diagonal : float
        Value written on the diagonal of a square matrix: 0 (default) or, like the
        dissertation, :data:`PROHIBITED` (99999 s) to mark a move to the same view.
    block_rows : int
        Rows computed at a time (memory stays ``block_rows × m × n_joints`` floats).

    Returns
    -------
    numpy.ndarray, shape (n, m)
        Move times in seconds; ``C[i, j]`` is the time from ``configs[i]`` to ``configs_to[j]``.
    """
    lim = _limits_array(limits)
    src = np.asarray(configs, dtype=float)
    if src.ndim != 2 or src.shape[1] != lim.shape[0]:
        raise ValueError(f"configs: expected shape (n, {lim.shape[0]}), got {src.shape}")
    if not np.all(np.isfinite(src)):
        raise ValueError("configs: joint values must be finite")
    square = configs_to is None
    dst = src if square else np.asarray(configs_to, dtype=float)
    if dst.ndim != 2 or dst.shape[1] != lim.shape[0]:
        raise ValueError(f"configs_to: expected shape (m, {lim.shape[0]}), got {dst.shape}")
    jk = _jerk_array(jerk, lim.shape[0])
    out = np.zeros((src.shape[0], dst.shape[0]))
    for start in range(0, src.shape[0], max(1, int(block_rows))):
        block = out[start:start + block_rows]
        block[...] = 0.0
        # joint by joint so that memory stays one (rows × m) slab per step
        for k in range(lim.shape[0]):
            d = src[start:start + block_rows, k][:, None] - dst[None, :, k]
            tk = joint_move_time(d, lim[k, 0], lim[k, 1], None if jk is None else jk[k])
            np.maximum(block, tk, out=block)
    if square:
        np.fill_diagonal(out, diagonal)
    return out


def random_configurations(n: int, ranges=UTR_JOINT_RANGES, rng=None) -> np.ndarray:
    """Uniform random joint-space samples, as the dissertation's random views (ch. 2 Methods).

    Parameters
    ----------
    n : int
        Number of configurations.
    ranges : array_like, shape (n_joints, 2)
        ``(low, high)`` per joint (mm, rad); default :data:`UTR_JOINT_RANGES`.
    rng : numpy.random.Generator or int, optional
        Random generator or seed.

    Returns
    -------
    numpy.ndarray, shape (n, n_joints)
    """
    r = np.asarray(ranges, dtype=float)
    if r.ndim != 2 or r.shape[1] != 2 or np.any(~np.isfinite(r)) or np.any(r[:, 1] < r[:, 0]):
        raise ValueError("ranges: expected an (n_joints, 2) array of finite (low, high) with low <= high")
    if int(n) < 0:
        raise ValueError(f"n: expected a non-negative number of configurations, got {n}")
    gen = np.random.default_rng(rng)
    return r[:, 0] + (r[:, 1] - r[:, 0]) * gen.random((int(n), r.shape[0]))
