"""Views as joint configurations: CSV files, random views, pose files through the robots package.

Planning works on joint configurations. A *view configuration file* is a CSV with a header row;
every other row is one joint configuration. An optional column named ``view`` groups rows into
views (several rows with the same ``view`` are alternative inverse-kinematics branches of that
view, e.g. PA-10 × UTR pairs); without it every row is its own view. The other columns are the
joints, in the robots' order and units (mm for prismatic, rad for revolute joints, or degrees
with ``degrees=True``):

* ``utr``: S1, S2, θ3, S4, θ5 (5 columns),
* ``pa10``: S1, S2, E1, E2, W1, W2 (6 columns),
* ``both``: the UTR's 5 then the PA-10's 6 (11 columns).

:func:`view_branches` is the hook from imaging views (source/detector poses, :class:`cbct.Geometry`,
e.g. read from a pose file by :func:`cbct.io.read_poses`) to joint configurations through the
robots' inverse kinematics (:func:`robots.solve_views`): every (UTR, PA-10) solution pair of a
view is one branch of it, and a move between two pairs takes as long as the slower robot
(:data:`planning.costs.BOTH_LIMITS` over the 11 joints side by side). Views the robots cannot
reach are reported with the robots' reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .costs import BOTH_LIMITS, PA10_LIMITS, UTR_JOINT_RANGES, UTR_LIMITS, random_configurations

__all__ = [
    "ROBOTS",
    "read_costs_csv",
    "read_view_configurations",
    "random_views",
    "ViewBranches",
    "view_branches",
    "configurations_from_geometry",
]

#: robot name -> (limits table, indices of revolute joints)
ROBOTS = {
    "utr": (UTR_LIMITS, (2, 4)),
    "pa10": (PA10_LIMITS, (0, 1, 2, 3, 4, 5)),
    "both": (BOTH_LIMITS, (2, 4, 5, 6, 7, 8, 9, 10)),
}


def read_costs_csv(path) -> np.ndarray:
    """Read a square cost matrix (s) from a comma-separated file without header.

    Raises ``ValueError`` naming the file when it is not a numeric matrix (shape and value
    checks are the solvers' :func:`planning.tsp.validate_costs`).
    """
    try:
        with open(path, "r", encoding="utf-8-sig") as fh:
            text = fh.read()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text CSV file") from None
    rows = [r for r in (line.strip() for line in text.splitlines()) if r and not r.startswith("#")]
    if not rows:
        raise ValueError(f"{path}: no numbers found (expected a square comma-separated matrix)")
    try:
        data = [[float(v) for v in r.replace(";", ",").split(",")] for r in rows]
    except ValueError as exc:
        raise ValueError(f"{path}: expected comma-separated numbers ({exc})") from None
    widths = {len(r) for r in data}
    if len(widths) != 1:
        raise ValueError(f"{path}: rows have different lengths {sorted(widths)} (expected a square matrix)")
    return np.array(data, dtype=float)


def read_view_configurations(path, robot: str = "utr", degrees: bool = False):
    """Read a view configuration CSV (see the module docstring).

    Returns
    -------
    list of numpy.ndarray
        One ``(k_i, n_joints)`` array per view in file order of first appearance (mm, rad).
    """
    if robot not in ROBOTS:
        raise ValueError(f"robot: expected one of {', '.join(ROBOTS)}, got {robot!r}")
    limits, revolute = ROBOTS[robot]
    n_joints = limits.shape[0]
    try:
        with open(path, "r", encoding="utf-8-sig") as fh:
            lines = [ln.strip() for ln in fh.read().splitlines()]
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text CSV file") from None
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if len(lines) < 2:
        raise ValueError(f"{path}: expected a header row and at least one configuration row")
    header = [h.strip().lower() for h in lines[0].split(",")]
    has_view = "view" in header
    joint_cols = [i for i, h in enumerate(header) if h != "view"]
    if len(joint_cols) != n_joints:
        raise ValueError(
            f"{path}: expected {n_joints} joint columns for robot {robot!r} (plus an optional 'view'), "
            f"got {len(joint_cols)}"
        )
    try:
        data = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]], dtype=float)
    except ValueError as exc:
        raise ValueError(f"{path}: expected numbers after the header row ({exc})") from None
    if data.ndim != 2 or data.shape[1] != len(header):
        raise ValueError(f"{path}: every row needs {len(header)} values like the header")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: joint values must be finite")
    q = data[:, joint_cols]
    if degrees:
        q[:, list(revolute)] = np.deg2rad(q[:, list(revolute)])
    if not has_view:
        return [row[None, :] for row in q]
    labels = data[:, header.index("view")]
    if np.any(labels != np.round(labels)):
        raise ValueError(f"{path}: the 'view' column must hold integers")
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(first)
    return [q[inverse == g] for g in order]


def random_views(n: int, rng=None, ranges=UTR_JOINT_RANGES) -> np.ndarray:
    """``n`` random UTR views drawn uniformly in joint space, as in ch. 2 Methods (mm, rad)."""
    return random_configurations(n, ranges, rng)


@dataclass(frozen=True, eq=False)
class ViewBranches:
    """The IK branches of the views a geometry asks for.

    Attributes
    ----------
    configs : list of numpy.ndarray
        One ``(k, n_joints)`` array per *reachable* view (mm, rad): its branches.
    views : numpy.ndarray of int
        ``views[m]`` is the geometry's index of ``configs[m]``.
    unreachable : list of (int, str)
        ``(view index, the robots' reason)`` for every view without a branch.
    robot : str
        ``"utr"``, ``"pa10"`` or ``"both"``: which joints ``configs`` hold.
    n_views : int
        Number of views in the geometry.
    """

    configs: list
    views: np.ndarray
    unreachable: list
    robot: str
    n_views: int

    @property
    def limits(self) -> np.ndarray:
        """The ``(v_max, a_max)`` table matching ``configs`` (:data:`ROBOTS`)."""
        return ROBOTS[self.robot][0]


def view_branches(geometry, robot: str = "both", placement=None) -> ViewBranches:
    """IK branches of every view through :func:`robots.solve_views`, unreachable views reported.

    Parameters
    ----------
    geometry : cbct.Geometry
        Imaging views (source and detector poses, mm).
    robot : {"both", "utr", "pa10"}
        ``"both"``: every (UTR, PA-10) pair as ``[q_utr, q_pa10]`` rows (eq. 4.2: up to 2 × 8 per
        view); ``"utr"``/``"pa10"``: that robot's solutions only (as the dissertation planned the
        UTR alone, Table 4-4). A view counts as reachable only when *both* robots reach it.
    placement : robots.RoomPlacement, optional
        Robot bases and mounts (default :func:`robots.default_placement`).

    Returns
    -------
    ViewBranches
    """
    if robot not in ROBOTS:
        raise ValueError(f"robot: expected one of {', '.join(ROBOTS)}, got {robot!r}")
    from robots import solve_views

    sols = solve_views(geometry, placement)
    configs, views, unreachable = [], [], []
    for i in range(sols.n_views):
        qu, qp = np.asarray(sols.utr[i], dtype=float), np.asarray(sols.pa10[i], dtype=float)
        if sols.reasons[i] or len(qu) == 0 or len(qp) == 0:
            unreachable.append((i, sols.reasons[i] or "no inverse-kinematics solution"))
            continue
        if robot == "utr":
            q = qu
        elif robot == "pa10":
            q = qp
        else:
            # all pairs: UTR branch a with PA-10 branch b is row a * len(qp) + b
            q = np.concatenate([np.repeat(qu, len(qp), axis=0), np.tile(qp, (len(qu), 1))], axis=1)
        configs.append(q)
        views.append(i)
    return ViewBranches(configs, np.asarray(views, dtype=np.int64), unreachable, robot, sols.n_views)


def configurations_from_geometry(geometry, robot: str = "both", placement=None):
    """Joint configurations (all IK branches) that place source and detector for each view.

    The hook from imaging views to planning: :func:`robots.solve_views` gives every UTR and
    PA-10 solution of each view; ``robot="both"`` returns all their pairs as
    ``[q_utr, q_pa10]`` rows (eq. 4.2: up to 2 × 8 per view).

    Parameters
    ----------
    geometry : cbct.Geometry
        Imaging views (source and detector poses, mm).
    robot : {"utr", "pa10", "both"}
        Which robot's joints to return.
    placement : robots.RoomPlacement, optional
        Robot bases and mounts (default :func:`robots.default_placement`).

    Returns
    -------
    list of numpy.ndarray, one ``(k_i, n_joints)`` array per view (mm, rad).

    Raises
    ------
    ValueError
        When a view cannot be reached, naming the view and the reason.
    """
    vb = view_branches(geometry, robot, placement)
    if vb.unreachable:
        i, reason = vb.unreachable[0]
        raise ValueError(f"views: view {i} cannot be reached ({reason})")
    return vb.configs
