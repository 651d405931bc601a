"""``cbct study``: the positioning-error sensitivity study (dissertation chapter 5)."""

from __future__ import annotations

import os
import re
import sys

HELP = ("Project the phantom through perturbed poses for each error case of Table 5-1, reconstruct by FDK "
        "with the nominal poses, and report r, RMS and relative errors, MTF and line profiles "
        "(results.json, results.csv, report.md and figures in --out).")


def _cases(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--cases: expected comma-separated case numbers such as 1,2,6, got {text!r}") from None
    if not values:
        raise ValueError(f"--cases: expected at least one case number, got {text!r}")
    return values


# Warp modules the study launches: exact line integrals, ray-marching, and on the CPU the FDK
# backprojection (on CUDA FDK's quad kernels are built per detector width, at first use)
STUDY_KERNELS = ("kernels.phantom_kernels", "kernels.projectors")
STUDY_CPU_KERNELS = ("kernels.cpu_backprojection", "kernels.fast_backprojection")


# StudyConfig field -> the option that sets it (errors about a value given on the command line name the option)
OPTIONS = {
    "size": "--size", "slices": "--slices", "phantom": "--phantom", "voxel_size_mm": "--voxel-size", "views": "--views", "detector": "--detector",
    "seeds": "--seeds", "seed": "--seed", "cases": "--cases", "projector": "--projector", "ray_steps": "--ray-steps",
    "phantom_blur_mm": "--phantom-blur", "filter": "--filter", "device": "--device", "trajectory": "--trajectory",
    "noise_i0": "--noise-i0", "noise_electronic_sigma": "--electronic-sigma", "noise_density": "--noise-density",
}


def _detector_shape(columns_rows) -> tuple[int, int]:
    """``--detector NU NV`` (columns first) -> the API's ``(nv, nu)``."""
    nu, nv = columns_rows
    if nu <= 0 or nv <= 0:
        raise ValueError(f"--detector: expected two positive integers NU NV (columns, then rows), got {nu} {nv}")
    return nv, nu


def _name_option(message: str, given) -> str:
    """``[FILE: ]field: ...`` -> ``--option: ...`` when ``field`` was given on the command line."""
    match = re.match(r"(?:.*?: )?(\w+): ", message)
    if match is None or match.group(1) not in given:
        return message
    rest = message[match.end():].replace("projector='raymarch'", "--projector raymarch")
    rest = re.sub(r"\bnoise_i0\b", "--noise-i0", rest)
    return f"{OPTIONS[match.group(1)]}: {rest}"


def add_arguments(p) -> None:
    p.add_argument("--config", metavar="STUDY.toml", help="study configuration ([study] keys, [[case]] tables)")
    p.add_argument("--size", type=int, help="volume size N (N^3 voxels; default 128, --full 512)")
    p.add_argument("--slices", type=int, help="slices along the rotation axis (default 32: a 16 mm slab; --full: size)")
    p.add_argument("--phantom", choices=["head", "shepp-logan"],
                   help="head (default): the life-size analytic head with fine detail, band-limited by --phantom-blur; "
                        "shepp-logan: Toft's phantom filling the grid, sharp")
    p.add_argument("--voxel-size", type=float, dest="voxel_size_mm", help="voxel size in mm (default 0.5)")
    p.add_argument("--views", type=int, help="number of views on the circle (default 360)")
    p.add_argument("--detector", type=int, nargs=2, metavar=("NU", "NV"),
                   help="detector columns, then rows -- columns first, unlike the API's (nv, nu) shapes "
                        "(default: cropped to the field of view; --full 1014 374)")
    p.add_argument("--seeds", type=int, help="random realisations per case (default 3)")
    p.add_argument("--seed", type=int, help="first seed (default 0)")
    p.add_argument("--cases", type=str, help="comma-separated case numbers (default: all of Table 5-1)")
    p.add_argument("--projector", choices=["analytic", "raymarch"], help="exact line integrals (default) or voxel ray-marching")
    p.add_argument("--ray-steps", type=int, dest="ray_steps", help="ray-marching steps per ray (--full: 2048)")
    p.add_argument("--phantom-blur", type=float, dest="phantom_blur_mm", metavar="MM",
                   help="band-limit the phantom by a Gaussian PSF of this sigma in mm, like a clinical CT volume "
                        "(default 0.5 for the head, 0 for shepp-logan)")
    p.add_argument("--filter", choices=["ram-lak", "shepp-logan", "cosine", "hamming", "hann"], help="FDK window")
    p.add_argument("--no-mtf", action="store_true", help="skip the sine-phantom MTF measurement")
    p.add_argument("--noise-i0", type=float, dest="noise_i0", metavar="PHOTONS",
                   help="photon noise: unattenuated photons per pixel of every case's projections, case 1 included "
                        "(Poisson counts, then -log; the gold standard stays noise-free; default: no noise)")
    p.add_argument("--electronic-sigma", type=float, dest="noise_electronic_sigma", metavar="COUNTS",
                   help="--noise-i0: standard deviation of additive Gaussian detector noise, in counts (default 0)")
    p.add_argument("--noise-density", type=float, dest="noise_density", metavar="PER_MM",
                   help="--noise-i0: attenuation in 1/mm of phantom density 1 (the Shepp-Logan skull; default 0.02)")
    p.add_argument("--trajectory", choices=["circle", "arc"],
                   help="full circle (default) or the short-scan arc the robots reach (needed for robot-derived cases)")
    p.add_argument("--device", help="cpu, cuda or cuda:N (default: cuda if present)")
    p.add_argument("--full", action="store_true", help="the dissertation's sizes: 512^3, 360 views of 1014x374 (GPU)")
    p.add_argument("--out", default="study-out", help="output folder (default study-out)")
    p.add_argument("--resume", action="store_true", help="reuse finished cases from an interrupted run in --out")
    p.add_argument("--cluster", metavar="SPEC",
                   help="run the cases on a Dask cluster: local:N (N worker processes here; with GPUs one each) or "
                        "tcp://HOST:PORT (a running scheduler); needs the 'cluster' extra")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or per-case lines")


def run(args) -> int:
    from ..progress import ProgressBar
    from ..study import StudyConfig, check_memory, load_config, run_study
    from ._common import cli_device

    if args.cluster is not None:
        from ..distributed import parse_cluster

        parse_cluster(args.cluster)  # a malformed spec is refused before any work
    elif args.device is not None:
        cli_device(args.device)  # a GPU asked for but absent: a one-line error naming --device, before any work

    overrides = {
        "size": args.size, "slices": args.slices, "phantom": args.phantom, "voxel_size_mm": args.voxel_size_mm, "views": args.views,
        "detector": _detector_shape(args.detector) if args.detector else None, "seeds": args.seeds, "seed": args.seed,
        "cases": _cases(args.cases) if args.cases is not None else None, "projector": args.projector,
        "ray_steps": args.ray_steps, "phantom_blur_mm": args.phantom_blur_mm, "filter": args.filter, "device": args.device, "trajectory": args.trajectory,
        "noise_i0": args.noise_i0, "noise_electronic_sigma": args.noise_electronic_sigma, "noise_density": args.noise_density,
    }
    if args.no_mtf:
        overrides["mtf"] = False
    overrides = {k: v for k, v in overrides.items() if v is not None}
    given = set(overrides)
    if args.full:
        from ..study import REFERENCE_DETECTOR, REFERENCE_RAY_STEPS, REFERENCE_SIZE

        full = {"size": REFERENCE_SIZE, "detector": REFERENCE_DETECTOR, "ray_steps": REFERENCE_RAY_STEPS}
        if args.slices is None:
            full["slices"] = None
        overrides = {**full, **overrides}
    try:
        config = load_config(args.config, **overrides) if args.config else StudyConfig(**overrides)
        check_memory(config)  # a study that cannot fit is refused before any work
    except ValueError as exc:
        raise ValueError(_name_option(str(exc), given)) from None
    if args.ray_steps is not None and config.projector != "raymarch":
        raise ValueError("--ray-steps: only used with --projector raymarch (the analytic projector's line integrals are exact)")
    if args.noise_density is not None and config.noise_i0 is None:
        raise ValueError("--noise-density: only used with --noise-i0 (photon noise)")

    out = args.out
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):
        raise ValueError(f"--out: the folder {parent} does not exist")
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out: {out} exists and is not a folder")

    def log(line):
        if not args.quiet:
            print(("\r\x1b[K" if sys.stderr.isatty() else "") + line, file=sys.stderr, flush=True)

    import contextlib

    with contextlib.ExitStack() as stack:
        client = None
        if args.cluster is not None:
            # connect first: a dead scheduler address is refused before any work; on the cluster the
            # workers load their own kernels, and the bar counts tasks done of total
            from ..distributed import cluster_client

            client = stack.enter_context(cluster_client(args.cluster, device=config.device, log=log))
        # compile (first run) the kernels the study launches now, at one visible moment, not behind the bar
        from ..device import preload_kernels, resolve_device

        try:
            device = resolve_device(config.device)
        except ValueError:
            if client is None:
                raise
            device = "cpu"  # a client without the workers' GPU builds the phantom and mask on the CPU (run_study)
        preload_kernels(STUDY_KERNELS + (STUDY_CPU_KERNELS if device == "cpu" else ()), device)
        with ProgressBar("study" if client is None else "study (tasks)", enabled=not args.quiet) as bar:
            results = run_study(config, out, resume=args.resume, progress=bar, log=log, client=client)
    print(summary_table(results))
    print(f"\nwrote {os.path.join(out, 'report.md')}, results.json, results.csv and figures")
    return 0


def summary_table(results: dict) -> str:
    rows = [("case", "errors", "r", "RMSe eq5.3", "RMS", "e %", "r vs phantom")]
    for c in results["cases"]:
        g, p = c["vs_gold"], c["vs_phantom"]
        rows.append((str(c["case"]), c["description"], f"{g['r']['mean']:.6f}", f"{g['rms_eq53']['mean']:.3g}",
                     f"{g['rms']['mean']:.4g}", f"{g['relative_error_percent']['mean']:.3f}", f"{p['r']['mean']:.5f}"))
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
