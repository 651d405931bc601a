"""From requested views to an imaging plan: both robots' IK, the fastest order, its move times.

:func:`plan_poses` takes the views as 4x4 poses (focal spot and detector frame, e.g. from
:func:`planning.salient.view_poses` or ``cbct.Geometry.to_poses``), solves both robots' inverse
kinematics (:func:`robots.solve_poses`: the UTR's 2 and the PA-10's up to 8 branches, joint
limits), treats every (UTR, PA-10) pair as a branch of its view, and chooses branches and order
together (:func:`planning.gtsp.solve_gtsp`; a move takes as long as the slower robot, Table 4-3
limits for the UTR).  The result, :class:`ImagingPlan`, lists the views in visiting order with
the poses the robots' forward kinematics put source and detector at, the joints, each move's
time, the total, the solver's proven lower bound, and every requested view the robots cannot
reach with its reason.  Stationary imaging (ch. 4): the imaging time is the sum of the moves
(exposures are not counted).  Plain arrays in and out; no CT imports.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .costs import BOTH_LIMITS
from .gtsp import branch_cost_tensor, choose_branches, solve_gtsp

__all__ = ["ImagingPlan", "plan_poses", "PLAN_FORMAT"]

PLAN_FORMAT = "cbct imaging plan"


@dataclass(frozen=True, eq=False)
class ImagingPlan:
    """An imaging plan; arrays are in visiting order (row ``k`` is the ``k``-th view imaged).

    Attributes
    ----------
    view_index : (n,) int -- each planned view's index among the requested views
    source_poses, detector_poses : (n, 4, 4) -- the robots' forward kinematics at ``q_utr`` /
        ``q_pa10`` (mm): the focal spot frame, and the detector frame (centre; x = u, y = v,
        z = u x v towards the source)
    q_utr : (n, 5) (mm, rad); q_pa10 : (n, 6) (rad)
    move_times_s : (n - 1,) or (n,) -- move ``k`` goes from view ``k`` to ``k + 1`` (closed: the last
        returns to the first)
    cost_matrix_s : (n, n) -- move times between the chosen branches, visiting order
    total_time_s, lower_bound_s : float -- the plan's time and the solver's proven lower bound (s)
    optimal : bool
    closed : bool
    unreachable : list of (int, str) -- requested views the robots cannot reach, with the reason
    n_requested : int
    given_order_s, random_order_s : float -- the same views in the requested / a random order,
        each with its best branches (s)
    solver : str; solve_seconds : float
    info : dict -- anything else worth recording (e.g. how the views were chosen)
    """

    view_index: np.ndarray
    source_poses: np.ndarray
    detector_poses: np.ndarray
    q_utr: np.ndarray
    q_pa10: np.ndarray
    move_times_s: np.ndarray
    cost_matrix_s: np.ndarray
    total_time_s: float
    lower_bound_s: float
    optimal: bool
    closed: bool
    unreachable: list
    n_requested: int
    given_order_s: float
    # (the solver's fields as planning.tsp.TourResult names them: a record of its own, read in one place)
    random_order_s: float
    solver: str
    solve_seconds: float
    info: dict = field(default_factory=dict)

    @property
    def n_views(self) -> int:
        return int(self.view_index.size)

    def to_dict(self) -> dict:
        """A JSON-ready dict (the plan file's content, see :func:`from_dict`)."""
        return {
            "format": PLAN_FORMAT,
            "version": 1,
            "units": "mm, rad, s; poses are 4x4 world <- frame matrices, rows of the matrix",
            "views": self.n_views,
            "requested_views": self.n_requested,
            "closed": bool(self.closed),
            "order": [int(i) for i in self.view_index],
            "source_poses_mm": self.source_poses.tolist(),
            "detector_poses_mm": self.detector_poses.tolist(),
            "q_utr": self.q_utr.tolist(),
            "q_pa10": self.q_pa10.tolist(),
            "move_times_s": self.move_times_s.tolist(),
            "total_time_s": float(self.total_time_s),
            "lower_bound_s": float(self.lower_bound_s),
            "optimal": bool(self.optimal),
            "cost_matrix_s": self.cost_matrix_s.tolist(),
            "given_order_s": float(self.given_order_s),
            "random_order_s": float(self.random_order_s),
            "solver": self.solver,
            "solve_seconds": float(self.solve_seconds),
            "unreachable": [{"view": int(i), "reason": r} for i, r in self.unreachable],
            "info": self.info,
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "plan") -> "ImagingPlan":
        """The inverse of :meth:`to_dict`; errors name ``source`` and the key."""
        if not isinstance(data, dict) or data.get("format") != PLAN_FORMAT:
            raise ValueError(f"{source}: not a {PLAN_FORMAT} (expected a JSON object with format {PLAN_FORMAT!r})")

        def arr(key, shape_tail, dtype=float):
            if key not in data:
                raise ValueError(f"{source}: missing key {key!r}")
            try:
                a = np.asarray(data[key], dtype=dtype)
            except (TypeError, ValueError, OverflowError):
                raise ValueError(f"{source}: {key!r} must hold numbers") from None
            if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or (dtype is float and not np.all(np.isfinite(a))):
                raise ValueError(f"{source}: {key!r} must be finite numbers of shape (n, {', '.join(map(str, shape_tail))})"
                                 if shape_tail else f"{source}: {key!r} must be a list of finite numbers")
            return a

        order = arr("order", (), np.int64)
        n = order.size
        S, D = arr("source_poses_mm", (4, 4)), arr("detector_poses_mm", (4, 4))
        qu, qp = arr("q_utr", (5,)), arr("q_pa10", (6,))
        for key, a in (("source_poses_mm", S), ("detector_poses_mm", D), ("q_utr", qu), ("q_pa10", qp)):
            if a.shape[0] != n:
                raise ValueError(f"{source}: {key!r} has {a.shape[0]} rows, expected {n} (one per view of 'order')")
        try:
            return cls(order, S, D, qu, qp, np.asarray(data.get("move_times_s", []), dtype=float),
                       np.asarray(data.get("cost_matrix_s", np.zeros((n, n))), dtype=float),
                       float(data.get("total_time_s", np.nan)), float(data.get("lower_bound_s", np.nan)),
                       bool(data.get("optimal", False)), bool(data.get("closed", False)),
                       [(int(u["view"]), str(u["reason"])) for u in data.get("unreachable", [])],
                       int(data.get("requested_views", n)), float(data.get("given_order_s", np.nan)),
                       float(data.get("random_order_s", np.nan)), str(data.get("solver", "")),
                       float(data.get("solve_seconds", np.nan)), dict(data.get("info", {})))
        except (TypeError, ValueError, KeyError, OverflowError) as exc:
            raise ValueError(f"{source}: malformed plan ({exc})") from None


def _pairs(sols, i):
    qu, qp = np.asarray(sols.utr[i], dtype=float), np.asarray(sols.pa10[i], dtype=float)
    # UTR branch a with PA-10 branch b is row a * len(qp) + b
    return np.concatenate([np.repeat(qu, len(qp), axis=0), np.tile(qp, (len(qu), 1))], axis=1)


def plan_poses(source_poses, detector_poses, *, placement=None, method: str = "exact", open_path: bool = False,
               time_limit: float | None = 10.0, skip_unreachable: bool = False, seed: int = 0,
               info: dict | None = None) -> ImagingPlan:
    """Plan the imaging of views given as poses (module docstring).

    Parameters
    ----------
    source_poses : (N, 4, 4) or (N, 3)
        Focal spots (mm, world).
    detector_poses : (N, 4, 4)
        Detector frames (centre; x = u, y = v, z = u x v towards the source).
    placement : robots.RoomPlacement, optional
        Robot bases and mounts (default :func:`robots.default_placement`).
    method : {"exact", "heuristic"}
        :func:`planning.gtsp.solve_gtsp`'s method (both report a proven lower bound).
    open_path : bool
        Open path (no return to the first view) instead of a closed tour.
    time_limit : float or None
        Solver seconds.
    skip_unreachable : bool
        Plan the reachable views and list the others; default: ``ValueError`` naming the first
        unreachable view and its reason.
    seed : int
        Seed of the random order reported for comparison.
    info : dict, optional
        Recorded in the plan as is.

    Returns
    -------
    ImagingPlan
    """
    from robots import default_placement, realised_poses, solve_poses

    if method not in ("exact", "heuristic"):
        raise ValueError(f"method: expected 'exact' or 'heuristic', got {method!r}")
    placement = default_placement() if placement is None else placement
    sols = solve_poses(source_poses, detector_poses, placement)
    n_req = sols.n_views
    unreachable = [(i, r or "no inverse-kinematics solution") for i, r in enumerate(sols.reasons)
                   if r or not sols.reachable[i]]
    if unreachable and not skip_unreachable:
        i, reason = unreachable[0]
        more = f" (and {len(unreachable) - 1} more)" if len(unreachable) > 1 else ""
        raise ValueError(f"views: view {i} cannot be reached ({reason}){more}")
    labels = np.array([i for i in range(n_req) if sols.reachable[i] and not sols.reasons[i]], dtype=np.int64)
    if labels.size < 2:
        raise ValueError(f"views: expected at least 2 reachable views, got {labels.size} of {n_req}")
    configs = [_pairs(sols, i) for i in labels]
    t0 = time.perf_counter()
    d = branch_cost_tensor(configs, BOTH_LIMITS)
    res = solve_gtsp(d, method, open_path=open_path, time_limit=time_limit)
    closed = not open_path
    rng = np.random.default_rng(seed)
    given = choose_branches(d, np.arange(labels.size), closed)[1]
    random = choose_branches(d, rng.permutation(labels.size), closed)[1]
    seconds = time.perf_counter() - t0

    order, br = np.asarray(res.order, dtype=np.int64), np.asarray(res.branches, dtype=np.int64)
    q = np.stack([configs[m][br[m]] for m in order])
    qu, qp = q[:, :5], q[:, 5:]
    Ts, Td = realised_poses(qu, qp, placement)
    bo = br[order]
    cm = d[order[:, None], bo[:, None], order[None, :], bo[None, :]]
    np.fill_diagonal(cm, 0.0)
    k = np.arange(order.size)
    moves = cm[k[:-1], k[1:]]
    if closed:
        moves = np.append(moves, cm[k[-1], 0])
    total = float(moves.sum())
    return ImagingPlan(labels[order], Ts, Td, qu, qp, moves, cm, total, float(res.lower_bound), bool(res.optimal),
                       closed, unreachable, n_req, float(given), float(random), res.method, seconds, dict(info or {}))
