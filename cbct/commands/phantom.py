"""``cbct phantom KIND OUTPUT``: write a phantom volume (Shepp-Logan, sine-wave MTF bar, ball).

The grid comes from a back-projector config file (``--config``: its ``volume size``,
``voxel size (isotropic)`` and ``isocenter``) or from ``--size``/``--voxel-size``
(centred on the isocentre unless ``--isocentre`` is given).  The format follows the output's
extension: raw float32 LE ``(nz, ny, nx)`` (the grid is not stored: keep the config), HDF5
with grid metadata and provenance, or a multi-page float32 TIFF with the grid in its
description.

* ``shepp-logan``: the 3D modified (Toft) Shepp-Logan phantom; ``--fov`` is the span of its
  unit cube (default: the grid's width, so the skull fills about 70 % of it); ``--original``
  for the original low-contrast densities; voxelised with ``--supersample``^3 samples in
  voxels cut by an edge.
* ``sine``: the chapter-5 sine-wave bar (``--frequencies`` lp/mm, default 0.13 .. 1); without
  a grid it builds its own of 0.25 mm voxels (or ``--voxel-size``) just large enough.  The
  measurement layout is stored in HDF5 outputs (attribute ``sine_layout``, JSON).
* ``ball``: a uniform ball of ``--radius`` mm (default a third of the grid width).

``--density`` scales every density (e.g. ``0.02`` for attenuation in 1/mm).
"""

from __future__ import annotations

import json
import os

import numpy as np

from ._common import (add_common, analytic_phantom, check_compress, cli_device, describe_output, provenance,
                      run_with_option_names, say)

HELP = "write a Shepp-Logan, sine-wave or ball phantom volume"
KINDS = ("shepp-logan", "sine", "ball")


def add_arguments(parser) -> None:
    parser.add_argument("kind", choices=KINDS, help="which phantom")
    parser.add_argument("output", help="volume file (.raw/.vol float32 LE, .h5, .tif)")
    parser.add_argument("--config", default=None, help="take the grid from this back-projector config file")
    parser.add_argument("--size", type=int, default=None, help="voxels per axis (cubic grid; default 128, sine: fitted)")
    parser.add_argument("--voxel-size", type=float, default=None, help="voxel edge in mm (default 1; sine: 0.25)")
    parser.add_argument("--isocentre", "--isocenter", dest="isocentre", type=float, default=None,
                        help="world coordinate of the centre of voxel [0,0,0] on every axis, mm (default: centred "
                             "grid; --isocenter, the config's spelling, is accepted too)")
    parser.add_argument("--fov", type=float, default=None, help="shepp-logan: span of the phantom's unit cube, mm")
    parser.add_argument("--original", action="store_true", help="shepp-logan: original (low-contrast) densities")
    parser.add_argument("--radius", type=float, default=None, help="ball: radius in mm")
    parser.add_argument("--density", type=float, default=None, help="multiply every density by this (default 1)")
    parser.add_argument("--frequencies", type=str, default=None,
                        help="sine: comma-separated frequencies in lp/mm (default 0.13,0.2,...,1.0)")
    parser.add_argument("--supersample", type=int, default=None,
                        help="shepp-logan, ball: samples per axis in edge voxels (default 3)")
    add_common(parser)


def _grid(args):
    from cbct.config import load_config
    from cbct.geometry import VolumeGrid

    if args.config is not None:
        if args.size is not None or args.voxel_size is not None or args.isocentre is not None:
            raise ValueError("--config: give either --config or --size/--voxel-size/--isocentre, not both")
        return load_config(args.config, geometry=False).grid, os.path.abspath(args.config)
    if args.size is not None and args.size <= 0:
        raise ValueError(f"--size: expected a positive integer, got {args.size}")
    if args.voxel_size is not None and not (np.isfinite(args.voxel_size) and args.voxel_size > 0):
        raise ValueError(f"--voxel-size: expected a positive number, got {args.voxel_size}")
    if args.isocentre is not None and not np.isfinite(args.isocentre):
        raise ValueError(f"--isocentre: expected a finite number, got {args.isocentre}")
    if args.kind == "sine" and args.size is None:
        if args.isocentre is not None:
            raise ValueError("--isocentre: needs --size for the sine phantom (it otherwise fits its own centred grid)")
        return None, None  # the sine phantom fits its own grid
    size = 128 if args.size is None else args.size
    voxel = (0.25 if args.kind == "sine" else 1.0) if args.voxel_size is None else args.voxel_size
    origin = None if args.isocentre is None else (args.isocentre,) * 3
    return VolumeGrid((size, size, size), voxel, origin), None


# API argument names in errors -> the options the user typed
_OPTION_OF = {"voxel_size_mm": "--voxel-size", "supersample": "--supersample", "grid shape": "--size",
              "origin_mm": "--isocentre"}


def run(args) -> int:
    return run_with_option_names(_run, args, _OPTION_OF)


def _run(args) -> int:
    from cbct import io
    from cbct.config import check_output_path
    output = os.path.abspath(args.output)
    grid, config_path = _grid(args)
    check_output_path(output, [config_path], "output")
    check_compress(args, output)
    if args.kind == "sine" and args.supersample is not None:
        raise ValueError("--supersample: not used by the sine phantom (its bars are sampled at voxel centres)")
    if args.kind != "sine" and args.frequencies is not None:
        raise ValueError(f"--frequencies: only used by the sine phantom, not {args.kind}")
    args.supersample = 3 if args.supersample is None else args.supersample
    args.density = 1.0 if args.density is None else args.density
    if not 1 <= args.supersample <= 16:
        raise ValueError(f"--supersample: expected an integer from 1 to 16, got {args.supersample}")
    if not np.isfinite(args.density) or args.density == 0:
        raise ValueError(f"--density: expected a non-zero finite number, got {args.density}")
    device = cli_device(args.device)
    if grid is not None:  # voxelised in memory, then written: both checked before any work
        from cbct.limits import check_host_memory

        check_host_memory(f"--size: the {' x '.join(map(str, grid.shape[::-1]))} float32 voxels", 4.0 * grid.n_voxels,
                          "give a smaller --size")
        io.check_output_space(output, grid.shape, args.compress)
    attrs = provenance("phantom", args, device=device)

    if args.kind == "sine":
        if args.fov is not None or args.radius is not None or args.original:
            raise ValueError("--fov/--radius/--original: not used by the sine phantom")
        import phantoms

        kwargs = {}
        if args.frequencies is not None:
            try:
                kwargs["frequencies_lp_per_mm"] = tuple(float(f) for f in args.frequencies.split(","))
            except ValueError:
                raise ValueError(f"--frequencies: expected comma-separated numbers in lp/mm, got {args.frequencies!r}") from None
        if grid is None and args.voxel_size is not None:
            kwargs["voxel_size_mm"] = args.voxel_size
        if args.density != 1.0:
            kwargs["white_level"] = args.density
        try:
            sine = phantoms.sine_phantom(grid, **kwargs)
        except ValueError as exc:
            message = str(exc)
            if message.startswith("frequencies_lp_per_mm: "):  # name the option the values came from
                message = ("--frequencies: " if args.frequencies is not None else "--size/--voxel-size: ") + message[23:]
            elif message.startswith("grid: ") and args.size is not None:
                message = "--size: " + message[6:] + "; leave --size out and the sine phantom fits its own grid"
            raise ValueError(message) from None
        volume, grid, layout = sine.volume, sine.grid, sine.layout
        attrs["sine_layout"] = json.dumps(
            {
                "frequencies_lp_per_mm": list(layout.frequencies_lp_per_mm),
                "z_index": layout.z_index,
                "y_index": layout.y_index,
                "regions": [list(r) for r in layout.regions],
                "white_range": list(layout.white_range),
                "black_range": list(layout.black_range),
                "white_level": layout.white_level,
                "black_level": layout.black_level,
            }
        )
        what = f"sine bars at {', '.join(f'{f:g}' for f in layout.frequencies_lp_per_mm)} lp/mm"
    else:
        phantom, what = analytic_phantom(args.kind, grid, fov=args.fov, radius=args.radius, density=args.density,
                                         original=args.original)
        volume = phantom.voxelize(grid, supersample=args.supersample, device=device)
    nz, ny, nx = grid.shape
    say(args, f"cbct phantom: {what}; grid {nx} x {ny} x {nz} of {grid.voxel_size_mm[0]:g} mm, voxel [0,0,0] at "
              f"({', '.join(f'{o:g}' for o in grid.origin_mm)}) mm -> {os.path.basename(output)}")
    io.write_volume(output, volume, grid, compression=args.compress, attrs=attrs)
    say(args, "cbct phantom: " + describe_output(args.output, volume.shape))
    return 0
