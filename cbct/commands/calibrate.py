"""``cbct calibrate``: simulate (or fit measured data of) the robot calibration of chapter 2."""

from __future__ import annotations

import os

from ._common import run_with_option_names

HELP = (
    "Kinematic calibration of the UTR or PA-10 (dissertation chapter 2): simulate the 50-pose "
    "FaroArm experiment (40 poses fit, 10 validate; 22 parameters for the UTR as the dissertation fits, "
    "the payload's deflection left unmodelled) and print the errors before and after calibration beside "
    "Table 2-7 -- a simulation of the method -- or fit your own CSV of joint values and measured positions."
)

LOADS = ("unloaded", "5kg", "28kg")


def add_arguments(parser) -> None:
    parser.add_argument("--robot", default="utr", metavar="{utr,pa10}", help="robot to calibrate (default utr)")
    parser.add_argument("--measurements", metavar="FILE.csv",
                        help="fit this CSV instead of simulating: columns <joint>_<unit> per joint "
                             "(unit mm, deg or rad), then x_mm, y_mm, z_mm")
    parser.add_argument("--load", default=None, metavar="{unloaded,5kg,28kg,all}",
                        help="UTR simulation: true deviations of Table 2-4 (unloaded), 2-5 (5kg) or 2-6 (28kg); "
                             "default all three (the PA-10 has one unloaded model; a CSV fit has no --load)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (poses, deviations, noise, split)")
    parser.add_argument("--poses", type=int, default=None, help="simulated poses (default 50)")
    parser.add_argument("--fit-poses", type=int, default=None, help="poses used for the fit, the rest validate (default 40)")
    parser.add_argument("--noise-mm", type=float, default=None,
                        help="simulated 3-D RMS measurement noise in mm (default 0.127, the FaroArm's)")
    parser.add_argument("--regularisation", type=float, default=1.0,
                        help="weight of the sum of squared DH deviations (mm, deg) in the cost (default 1)")
    parser.add_argument("--parameters", type=int, choices=(22, 26), default=None,
                        help="UTR: fit 22 parameters (default: the transform and joints 1-4, as the dissertation) "
                             "or 26 (joint 5 too)")
    parser.add_argument("--no-deflection", action="store_true",
                        help="UTR simulation: leave out the payload's deflection (default: 0 / 45 / 250 um worst "
                             "case at 0 / 5 / 28 kg, unmodelled by the fit)")
    parser.add_argument("--write-measurements", metavar="FILE.csv",
                        help="also write the simulated poses and measurements as CSV (needs a single --load for the UTR)")
    parser.add_argument("-q", "--quiet", action="store_true", help="print only the error table")


# the simulation's options (an option that does not apply is refused, never ignored)
SIMULATION_OPTIONS = (("poses", "--poses"), ("fit_poses", "--fit-poses"), ("noise_mm", "--noise-mm"),
                      ("load", "--load"), ("write_measurements", "--write-measurements"))
SIMULATION_DEFAULTS = {"poses": 50, "fit_poses": 40, "noise_mm": 0.127, "load": "all"}


def run(args) -> int:
    robot = str(args.robot).lower().replace("-", "")
    if robot not in ("utr", "pa10"):
        raise ValueError(f"--robot: expected utr or pa10, got {args.robot!r}")
    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    if args.load is not None and args.load not in LOADS + ("all",):
        raise ValueError(f"--load: expected unloaded, 5kg, 28kg or all, got {args.load!r}")
    if args.measurements:
        for dest, option in SIMULATION_OPTIONS:
            if getattr(args, dest) is not None:
                raise ValueError(f"{option}: only used when simulating, not with --measurements (the CSV's poses "
                                 "and measurements are fitted as they are)")
    elif robot == "pa10" and args.load is not None:
        raise ValueError(f"--load: only the UTR is simulated under loads (Tables 2-4 to 2-6); the PA-10 model "
                         f"has no {args.load} case (leave --load out)")
    for dest, value in SIMULATION_DEFAULTS.items():
        if getattr(args, dest) is None:
            setattr(args, dest, value)
    args.robot = robot
    if args.measurements and not os.path.isfile(args.measurements):
        raise ValueError(f"--measurements: {args.measurements}: "
                         + ("file does not exist" if not os.path.exists(args.measurements) else "is not a file"))
    if args.write_measurements:
        folder = os.path.dirname(os.path.abspath(args.write_measurements))
        if not os.path.isdir(folder):
            raise ValueError(f"--write-measurements: output folder {folder} does not exist")
        if os.path.isdir(args.write_measurements):
            raise ValueError(f"--write-measurements: {args.write_measurements} is a folder, expected a file name")
    return run_with_option_names(_run, args, _OPTION_OF, tail=lambda text: text.replace("n_poses", "--poses"))


# Python parameter names in the calibration's messages -> the options that set them
_OPTION_OF = {"seed": "--seed", "n_poses": "--poses", "n_fit": "--fit-poses", "noise_mm": "--noise-mm", "regularisation": "--regularisation"}


def _run(args) -> int:
    from robots.calibration import (calibrate_from_csv, format_deviation_table, format_error_table,
                                    robot_chain, simulate_calibration, write_measurements_csv)

    if args.robot != "utr" and (args.parameters is not None or args.no_deflection):
        raise ValueError(f"--{'parameters' if args.parameters is not None else 'no-deflection'}: only for --robot utr")
    if args.measurements and args.no_deflection:
        raise ValueError("--no-deflection: only for the simulation, not with --measurements")
    if args.measurements:
        joints = (1, 2, 3, 4) if (args.robot == "utr" and args.parameters == 22) else None
        results = [calibrate_from_csv(args.measurements, args.robot, seed=args.seed, regularisation=args.regularisation,
                                      fit_joints=joints)]
    else:
        loads = (LOADS if args.load == "all" else (args.load,)) if args.robot == "utr" else ("unloaded",)
        if args.write_measurements and len(loads) > 1:
            raise ValueError("--write-measurements: choose one --load (unloaded, 5kg or 28kg) to write")
        results = []
        for load in loads:
            res, q, meas = simulate_calibration(args.robot, seed=args.seed, load=load, n_poses=args.poses,
                                                n_fit=args.fit_poses, noise_mm=args.noise_mm,
                                                regularisation=args.regularisation, return_data=True,
                                                fit_joints=None if args.parameters == 26 else "dissertation",
                                                deflection=not args.no_deflection)
            results.append(res)
        if args.write_measurements:
            write_measurements_csv(args.write_measurements, robot_chain(args.robot), q, meas)
    print(format_error_table(results))
    if not args.quiet:
        for res in results:
            print()
            print(format_deviation_table(res))
            if res.truth is not None:
                print(f"Calibrated model against the noise-free truth: RMS {res.truth['workspace_rms_mm']:.3f} mm "
                      "over 1000 random poses")
    return 0
