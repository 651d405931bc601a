"""Helpers shared by the data commands (backproject, project, phantom)."""

from __future__ import annotations

import json
import os
import sys


def say(args, message: str) -> None:
    """One informational line on stderr, unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        print(message, file=sys.stderr, flush=True)


def core(name: str):
    """A public function of the ``cbct`` package (e.g. ``fdk``), or a one-line error if absent."""
    import cbct

    try:
        return getattr(cbct, name)
    except (AttributeError, ImportError) as exc:
        raise RuntimeError(f"cbct.{name} is not available in this installation ({exc})") from None


def provenance(command: str, args, config_text: str | None = None, *, device: str | None = None, seed=None) -> dict:
    """Attributes recorded in every output (HDF5 attributes, TIFF description, raw sidecar):
    the command, its arguments, the config text, the device, the seed, the command line and
    the package and Warp versions (see :mod:`cbct.provenance`)."""
    from cbct.provenance import NO_SEED, provenance_record

    options = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "command"}
    record = provenance_record(device=device, seed=NO_SEED if seed is None else seed)
    record.pop("created_utc", None)  # the writers stamp the time themselves
    attrs = {
        "command": f"cbct {command}",
        "arguments": json.dumps(options, default=str, sort_keys=True),
        "working_directory": os.getcwd(),
        **record,
    }
    if config_text is not None:
        attrs["config_text"] = config_text
    return attrs


def memory_budget(args) -> int | None:
    """``--memory`` in bytes (None when not given); errors name the option."""
    value = getattr(args, "memory", None)
    if value is None:
        return None
    from cbct.streaming import parse_memory

    return parse_memory(value, "--memory")


def add_memory(parser) -> None:
    parser.add_argument("--memory", metavar="SIZE", default=None,
                        help="bound the memory used on the device and on the host (each), e.g. 8GB, 512MB, 2GiB: "
                             "the volume is processed in z-slabs and the views in chunks (same result)")


def cli_device(value, source: str = "--device") -> str:
    """:func:`cbct.device.resolve_device` for a command-line value: errors name ``source``
    (the option or config key) once and give command-line advice (``--device cpu``)."""
    from cbct.device import resolve_device

    try:
        return resolve_device(value)
    except ValueError as exc:
        if value is None:
            raise
        message = str(exc)
        message = message[len("device: "):] if message.startswith("device: ") else message
        message = message.replace("(use device='cpu')", "(use --device cpu)").replace(
            "'cpu', 'cuda', 'cuda:N' or None", "cpu, cuda or cuda:N")
        raise ValueError(f"{source}: {message}") from None


def run_with_option_names(run, args, option_of: dict, tail=lambda text: text) -> int:
    """``run(args)``, with a ``ValueError`` that starts with a Python parameter name in
    ``option_of`` (``"n_fit: ..."``) renamed to its command-line option (``"--fit-poses: ..."``);
    ``tail`` may rename names in the rest of the message too."""
    try:
        return run(args)
    except ValueError as exc:
        message = str(exc)
        name = message.split(":", 1)[0]
        if name in option_of:
            raise ValueError(option_of[name] + tail(message[len(name):])) from None
        raise


def choose_device(args, cfg) -> str:
    """``--device`` if given, else the config's ``device`` key, resolved (errors name the source)."""
    if args.device is not None:
        return cli_device(args.device)
    return cli_device(cfg.device, cfg.where("device"))


def add_common(parser, *, device: bool = True) -> None:
    parser.add_argument("-q", "--quiet", action="store_true", help="no summary line and no progress bar on stderr")
    if device:
        parser.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the config's 'device', else CUDA if present)")
    parser.add_argument("--compress", action="store_true", help="compress HDF5 (gzip) or TIFF (deflate) output, losslessly")


def check_compress(args, output: str, where: str = "output") -> None:
    """``--compress`` applies to HDF5 and TIFF outputs only: refused for a raw one."""
    from cbct.io import file_format

    if getattr(args, "compress", False) and file_format(output, where) == "raw":
        raise ValueError(f"--compress: {output} is a raw file, which is never compressed (write .h5 or .tif, "
                         "or leave --compress out)")
    if getattr(args, "compress", False) and output.lower().endswith((".nii", ".nii.gz")):
        raise ValueError(f"--compress: {output} is NIfTI, compressed by its name (.nii.gz) and never by --compress")


def describe_output(path: str, shape) -> str:
    from cbct.io import file_format

    dims = " x ".join(str(n) for n in shape)
    return f"wrote {path} ({dims} float32, {file_format(path)})"


def analytic_phantom(kind: str, grid, *, fov=None, radius=None, density=1.0, original=False):
    """``(phantom, description)`` for ``kind`` "shepp-logan" or "ball", centred on ``grid``.

    Shepp-Logan: its unit cube spans ``fov`` mm (default: the grid's x width); ball: ``radius``
    mm (default: a third of the grid's x width).  ``density`` multiplies the densities.
    """
    import numpy as np

    for name, value in (("--fov", fov), ("--radius", radius)):
        if value is not None and not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive number, got {value}")
    if not (np.isfinite(density) and density != 0):
        raise ValueError(f"--density: expected a non-zero finite number, got {density}")
    try:
        import phantoms
    except ImportError as exc:  # pragma: no cover - the package ships phantoms/
        raise RuntimeError(f"the phantoms package is not available ({exc})") from None
    width = grid.nx * grid.voxel_size_mm[0]
    centre = tuple(float(c) for c in grid.centre_mm)
    if kind == "shepp-logan":
        if radius is not None:
            raise ValueError("--radius: only used by the ball phantom")
        fov = width if fov is None else fov
        phantom = phantoms.shepp_logan_3d(fov_mm=fov, modified=not original, centre_mm=centre, scale_density=density)
        return phantom, f"{'original' if original else 'modified'} Shepp-Logan phantom (unit cube {fov:g} mm)"
    if kind == "ball":
        if fov is not None or original:
            raise ValueError("--fov/--original: only used by the shepp-logan phantom")
        radius = width / 3 if radius is None else radius
        return phantoms.ball(radius, density, centre), f"ball of radius {radius:g} mm"
    raise ValueError(f"phantom: expected shepp-logan or ball, got {kind!r}")
