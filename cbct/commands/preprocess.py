"""``cbct preprocess CONFIG --output FILE``: a back-projector config's projections as line integrals.

Reads the projections the config names (a raw/HDF5/TIFF file, a folder or glob of per-view
TIFF/PNG images, a BigTIFF stack or a DXchange file), applies its preprocessing keys (``input
file flat``, ``input file dark``, ``flat and dark fields``, ``air region``, ``bad pixel mask``,
``detector crop``, ``detector binning``; see :mod:`cbct.preprocess`) view block by view block,
and writes the line integrals with the matching geometry (HDF5 and TIFF store it; a raw file
gets its sidecar).  Reconstruct them later with a config whose ``input file volume`` is FILE
and whose detector keys describe the processed detector, or use the preprocessing keys in
``cbct backproject`` directly.  Everything is checked before anything is written; the output
appears atomically.
"""

from __future__ import annotations

from ._common import add_common, check_compress, describe_output, provenance, say

HELP = "detector counts (flat/dark fields, bad pixels, crop, binning) of a config's projections -> line integrals"

#: views read, converted and written at a time (bounded memory)
CHUNK_VIEWS = 16


def add_arguments(parser) -> None:
    parser.add_argument("config", help="back-projector config file with the projections and the preprocessing keys")
    parser.add_argument("--output", required=True,
                        help="line-integral projections to write (.h5, .tif or .raw with a .json sidecar)")
    add_common(parser, device=False)


def run(args) -> int:
    from cbct import io
    from cbct.config import check_backproject_files, check_output_path, load_config
    from cbct.preprocess import config_preprocessor, preprocessed_reader
    from cbct.scanner_files import open_scan_reader

    cfg = load_config(args.config)
    check_backproject_files(cfg)
    pre = config_preprocessor(cfg)
    if pre is None:
        raise ValueError(f"{cfg.path}: no preprocessing keys ('input file flat', 'air region', 'bad pixel mask', "
                         "'detector crop', 'detector binning'): nothing to do")
    check_output_path(args.output, cfg.input_paths, "--output")
    check_compress(args, args.output, "--output")
    geometry = pre.geometry(cfg.geometry)
    shape = (cfg.n_projections, *cfg.detector_shape)
    attrs = provenance("preprocess", args, cfg.text) | {"config_file": cfg.path or ""}
    with open_scan_reader(cfg.projections_path, shape) as raw:
        reader = preprocessed_reader(raw, pre)
        with io.projections_writer(args.output, geometry, compression=args.compress, attrs=attrs) as out:
            for start in range(0, cfg.n_projections, CHUNK_VIEWS):
                stop = min(start + CHUNK_VIEWS, cfg.n_projections)
                out.write(start, reader.read(start, stop))
    if pre.counts:
        say(args, f"cbct preprocess: {pre.n_clipped} non-positive I - dark value(s) clipped to {pre.clip_counts:g} counts")
    nv, nu = geometry.shape
    say(args, f"cbct preprocess: detector {nu} x {nv} (x by y) of {geometry.pixel_pitch_mm[0, 0]:g} x "
              f"{geometry.pixel_pitch_mm[0, 1]:g} mm; " + describe_output(args.output, (cfg.n_projections, nv, nu)))
    return 0
