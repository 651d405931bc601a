# robotic-cbct's 'robots' package (import cbct looks for this line to tell it from another distribution's 'robots')
"""Robot kinematics (UTR, PA-10-6CE), calibration and positioning-error models.

Modules: :mod:`robots.chain` (DH chains: FK, Jacobian, condition number), :mod:`robots.utr`,
:mod:`robots.pa10` (robot models with analytic IK), :mod:`robots.views` (two-robot view
solver, room placement), :mod:`robots.calibration` (chapter 2 calibration), :mod:`robots.errors`
(Table 5-1 and robot-derived positioning errors, as 4x4 pose perturbations: robots know no CT).  Units: mm and rad.
"""

from cbct.lazy import lazy_exports  # the foundation's loader (imports nothing of the CT layer)

# (a table of names, as planning/__init__.py and cbct/__init__.py have theirs; the loader is cbct.lazy)
# public name -> module (imported on first access, so `import robots` stays light)
_LAZY = {
    "DHChain": "robots.chain",
    "UTR": "robots.utr",
    "PA10": "robots.pa10",
    "IKSolutions": "robots.ik",
    "RoomPlacement": "robots.views",
    "default_placement": "robots.views",
    "solve_views": "robots.views",
    "solve_poses": "robots.views",
    "solve_view_arrays": "robots.views",
    "realised_poses": "robots.views",
    "simulate_calibration": "robots.calibration",
    "calibrate": "robots.calibration",
    "calibrate_from_csv": "robots.calibration",
    "draw_unit_errors": "robots.errors",
    "uniform_pose_perturbations": "robots.errors",
    "end_effector_levers": "robots.errors",
    "table_5_1_cases": "robots.errors",
    "robot_derived_poses": "robots.errors",
}

__all__ = list(_LAZY)

#: names that are gone -> what to use instead (robots know no CT: they return 4x4 poses)
_REMOVED = {
    "realised_geometry": "robots return poses; build the views on the CT side with "
                         "cbct.Geometry.from_poses(*robots.realised_poses(q_utr, q_pa10, ...), shape, pixel_pitch_mm)",
}

__getattr__, __dir__ = lazy_exports(__name__, _LAZY, removed=_REMOVED)
