"""Imaging plan files (``cbct plan --prior ... --output plan.json``) and the views they hold.

A plan file is one JSON object (:meth:`planning.imaging.ImagingPlan.to_dict`): the views in
visiting order as 4x4 source and detector poses (the robots' forward kinematics at the planned
joints), the joints, the order, each move's time, the total and its proven lower bound, and the
requested views the robots cannot reach with their reasons.  :func:`plan_geometry` turns it into
the :class:`~cbct.Geometry` that ``cbct project`` and ``cbct backproject`` use when a config's
``input file geometry:`` names a ``.json`` plan file; the detector's pixel counts and pitch come
from the config (a pose carries no pitch).
"""

from __future__ import annotations

import json
import os

from .atomic import atomic_write
from .geometry import Geometry

__all__ = ["write_plan", "read_plan", "plan_geometry", "is_plan_file"]


def is_plan_file(path) -> bool:
    """True for a ``.json`` path (the plan file's extension; pose files are text of 12 numbers a line)."""
    return os.fspath(path).lower().endswith(".json")


def write_plan(path, plan, attrs: dict | None = None) -> None:
    """Write ``plan`` (an :class:`~planning.imaging.ImagingPlan`) as JSON, atomically; ``attrs``
    (e.g. provenance) are stored under ``"provenance"``."""
    data = plan.to_dict()
    if attrs:
        data["provenance"] = attrs
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=1, default=str)
        f.write("\n")


def read_plan(path):
    """Read a plan file; returns an :class:`~planning.imaging.ImagingPlan`.  Errors name the file."""
    from planning.imaging import ImagingPlan

    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: plan file does not exist") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a JSON plan file ({exc.__class__.__name__}: {exc})") from None
    return ImagingPlan.from_dict(data, path)


def plan_geometry(path, shape, pitch, expected_count: int | None = None) -> Geometry:
    """The plan's views in visiting order as a :class:`~cbct.Geometry` (``Geometry.from_poses``).

    ``shape`` (nv, nu) and ``pitch`` (du, dv) in mm are the detector's; ``expected_count`` must
    match the number of planned views when given.
    """
    plan = read_plan(path)
    if expected_count is not None and plan.n_views != int(expected_count):
        raise ValueError(f"{os.fspath(path)}: the plan has {plan.n_views} views, expected {int(expected_count)} "
                         "(one per projection)")
    try:
        return Geometry.from_poses(plan.source_poses, plan.detector_poses, shape, pitch)
    except ValueError as exc:
        raise ValueError(f"{os.fspath(path)}: {exc}") from None
