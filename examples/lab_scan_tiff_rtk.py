"""A lab's acquisition, end to end: detector counts with flat and dark fields in a TIFF folder
and an RTK geometry file, reconstructed by one ``cbct backproject`` config into a ``.nrrd`` that
ITK (or 3D Slicer) reads with the right spacing and origin.

The acquisition is simulated so the answer is known: a 20 mm water-like ball (0.02 /mm) at
(6, -4, 3) mm, a circular scan about the y axis as RTK describes it (``rtksimulatedgeometry``:
source 600 mm and detector 1000 mm from the focal spot, with a 2 mm detector offset and 1 degree of
in-plane tilt), 16-bit counts with 20 000 photons of open beam per pixel, a non-uniform flat
field, a dark field and Poisson noise::

    python examples/lab_scan_tiff_rtk.py OUTPUT_FOLDER [--views 90 --pixels 96 --size 64]

writes into OUTPUT_FOLDER::

    projections/view_0000.tif ...   counts, uint16, one file per view
    flat.tif, dark.tif              10 flat frames (averaged) and one dark frame
    geometry.xml                    RTK ThreeDCircularProjectionGeometry (version 3, with matrices)
    scan.cfg                        the back-projector config (below)
    ball.nrrd                       the reconstruction (after running cbct backproject)

and prints what ITK reads back.  scan.cfg is::

    input file volume: projections/view_*.tif
    input file geometry: geometry.xml
    input file flat: flat.tif
    input file dark: dark.tif
    output file: ball.nrrd
    ...

Needs the ``formats`` extra (tifffile, pynrrd); SimpleITK (extra ``itk``), when installed,
does the final check as ITK.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
if importlib.util.find_spec("cbct") is None:  # run from a checkout without installing
    sys.path.insert(0, os.path.dirname(HERE))


def simulate(folder: str, views: int = 90, pixels: int = 96, size: int = 64, seed: int = 0) -> str:
    """Write the acquisition and its config into ``folder``; returns the config's path."""
    import tifffile

    import phantoms
    from cbct.interop import from_rtk, write_rtk_geometry
    from cbct.preprocess import to_counts

    os.makedirs(os.path.join(folder, "projections"), exist_ok=True)
    pitch = 1.6  # mm at the detector (magnification 1000/600: 0.96 mm at the isocentre)
    rtk_parameters = {"sid": 600.0, "sdd": 1000.0, "gantry_deg": np.linspace(0.0, 360.0, views, endpoint=False),
                      "projection_offset_x": 2.0, "in_plane_deg": 1.0}
    geometry = from_rtk(rtk_parameters, (pixels, pixels), (pitch, pitch))
    write_rtk_geometry(os.path.join(folder, "geometry.xml"), geometry)

    rng = np.random.default_rng(seed)
    line_integrals = phantoms.ball(10.0, 0.02, (6.0, -4.0, 3.0)).line_integrals(geometry, device="cpu")
    jj, ii = np.mgrid[0:pixels, 0:pixels]
    beam = 20000.0 * (1.0 - 0.3 * ((ii - pixels / 2) ** 2 + (jj - pixels / 2) ** 2) / pixels ** 2)  # heel / gain
    dark = 300.0 + 20.0 * rng.random((pixels, pixels))
    flats = rng.poisson(np.broadcast_to(beam, (10, pixels, pixels))) + dark
    tifffile.imwrite(os.path.join(folder, "flat.tif"), flats.astype(np.uint16))
    tifffile.imwrite(os.path.join(folder, "dark.tif"), np.round(dark).astype(np.uint16))
    for k in range(views):
        counts = to_counts(line_integrals[k], beam + dark, dark, rng=rng)
        tifffile.imwrite(os.path.join(folder, "projections", f"view_{k:04d}.tif"),
                         np.clip(np.round(counts), 0, 65535).astype(np.uint16))

    voxel = 0.96 * 64 / size * 0.75  # a grid covering the ball with a margin
    config = f"""# counts from a TIFF folder + an RTK geometry -> a NRRD for ITK / 3D Slicer
input file volume: projections/view_*.tif
input file geometry: geometry.xml
input file flat: flat.tif
input file dark: dark.tif
output file: ball.nrrd
number of projections: {views}
number of detectors x: {pixels}
number of detectors y: {pixels}
detector element size x (mm): {pitch}
detector element size y (mm): {pitch}
voxel size (isotropic): {voxel:.6g}
isocenter: {-(size - 1) / 2 * voxel:.6g}
volume size: {size}
filter: hann
"""
    path = os.path.join(folder, "scan.cfg")
    with open(path, "w", encoding="utf-8") as f:
        f.write(config)
    return path


def check(folder: str) -> dict:
    """What ITK (SimpleITK; pynrrd without it) reads back: spacing, origin and the ball's value
    at its known centre (6, -4, 3) mm."""
    path = os.path.join(folder, "ball.nrrd")
    try:
        import SimpleITK as sitk
    except ImportError:
        sitk = None
    if sitk is not None:
        image = sitk.ReadImage(path)
        index = image.TransformPhysicalPointToIndex((6.0, -4.0, 3.0))
        array = sitk.GetArrayViewFromImage(image)
        k, j, i = index[2], index[1], index[0]
        return {"reader": "SimpleITK", "spacing": image.GetSpacing(), "origin": image.GetOrigin(),
                "direction": image.GetDirection(), "centre_value": float(array[k - 1:k + 2, j - 1:j + 2, i - 1:i + 2].mean())}
    import nrrd

    data, header = nrrd.read(path)
    spacing = np.diag(header["space directions"])
    index = np.round((np.array([6.0, -4.0, 3.0]) - header["space origin"]) / spacing).astype(int)
    i, j, k = index
    return {"reader": "pynrrd", "spacing": tuple(spacing), "origin": tuple(header["space origin"]),
            "centre_value": float(data[i - 1:i + 2, j - 1:j + 2, k - 1:k + 2].mean())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder")
    parser.add_argument("--views", type=int, default=90)
    parser.add_argument("--pixels", type=int, default=96)
    parser.add_argument("--size", type=int, default=64)
    args = parser.parse_args(argv)
    config = simulate(args.folder, args.views, args.pixels, args.size)
    from cbct.cli import main as cbct_main

    status = cbct_main(["backproject", config])
    if status:
        return status
    result = check(args.folder)
    print(f"{result['reader']} reads {os.path.join(args.folder, 'ball.nrrd')}: spacing {result['spacing']} mm, origin "
          f"{result['origin']} mm; mean of the 27 voxels around the ball's centre {result['centre_value']:.4f} /mm "
          "(the ball is 0.02 /mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
