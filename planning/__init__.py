# robotic-cbct's 'planning' package (import cbct looks for this line to tell it from another distribution's 'planning')
"""View-ordering planner: move-time cost matrices and TSP / generalised-TSP solvers.

Modules: :mod:`planning.costs` (synchronised rest-to-rest move times, Table 4-3 limits),
:mod:`planning.tsp` (brute force, Held–Karp, Little's branch and bound and its to-the-right
variation, nearest neighbour, iterated Lin–Kernighan search with tour merging, proven-optimal
integer programming), :mod:`planning.gtsp` (one IK branch per view chosen with the order),
:mod:`planning.views`
(CSV files, random views, imaging views -> joint configurations via :mod:`robots`),
:mod:`planning.salient` (views from a prior volume: edge points, Hough clusters, tangent views;
Tuy coverage), :mod:`planning.imaging` (requested views as poses -> both robots' IK, the
fastest order, an :class:`ImagingPlan`).
Units: mm, rad, s.
"""

from cbct.lazy import lazy_exports  # the foundation's loader (imports nothing of the CT layer)

# (a table of names, as robots/__init__.py and cbct/__init__.py have theirs; the loader is cbct.lazy)
# public name -> module (imported on first access, so `import planning` stays light)
_LAZY = {
    "UTR_LIMITS": "planning.costs",
    "PA10_LIMITS": "planning.costs",
    "BOTH_LIMITS": "planning.costs",
    "joint_move_time": "planning.costs",
    "move_time": "planning.costs",
    "move_time_matrix": "planning.costs",
    "random_configurations": "planning.costs",
    "TourResult": "planning.tsp",
    "solve": "planning.tsp",
    "tour_cost": "planning.tsp",
    "solve_brute_force": "planning.tsp",
    "solve_held_karp": "planning.tsp",
    "solve_branch_and_bound": "planning.tsp",
    "solve_nearest_neighbour": "planning.tsp",
    "solve_local_search": "planning.tsp",
    "solve_exact": "planning.tsp",
    "PlanResult": "planning.gtsp",
    "branch_cost_tensor": "planning.gtsp",
    "choose_branches": "planning.gtsp",
    "solve_gtsp": "planning.gtsp",
    "nearest_branch_plan": "planning.gtsp",
    "configurations_from_geometry": "planning.views",
    "salient_views": "planning.salient",
    "SalientViews": "planning.salient",
    "edge_points": "planning.salient",
    "hough_clusters": "planning.salient",
    "sphere_directions": "planning.salient",
    "view_poses": "planning.salient",
    "plan_poses": "planning.imaging",
    "ImagingPlan": "planning.imaging",
}

__all__ = list(_LAZY)

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)
