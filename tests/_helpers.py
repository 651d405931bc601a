"""Helpers several test files share (tests/ is on sys.path when pytest collects them)."""

from __future__ import annotations

import contextlib
import io as _io
import os
from importlib import metadata

import numpy as np

from cbct.geometry import Geometry

from cbct.cli import main


def run_cli(argv):
    """``cbct.cli.main(argv)`` in-process: (exit status, stdout, stderr)."""
    out, err = _io.StringIO(), _io.StringIO()
    env = os.environ.pop("CBCT_DEBUG", None)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            status = main(list(argv))
    finally:
        if env is not None:
            os.environ["CBCT_DEBUG"] = env
    return status, out.getvalue(), err.getvalue()


def installed(distribution: str) -> bool:
    """Whether the named distribution (e.g. ``itk-rtk``) is installed."""
    try:
        metadata.distribution(distribution)
    except metadata.PackageNotFoundError:
        return False
    return True


def write_circular_scan(folder, *, n_views, nv, nu, size, pitch_mm, extra=""):
    """A circular scan's appendix config ``folder/scan.cfg`` and ``angles.txt`` (``n_views``
    evenly over 360 deg; source 100 mm and detector 60 mm from the isocentre; ``nu`` columns by
    ``nv`` rows of square ``pitch_mm`` pixels; a ``size``^3 grid of 1 mm voxels centred on the
    isocentre; device cpu), ``extra`` appended; returns the config's path."""
    angles = np.arange(n_views) * (360.0 / n_views)
    (folder / "angles.txt").write_text("".join(f"{a!r}\n" for a in angles.tolist()))
    cfg = folder / "scan.cfg"
    cfg.write_text(
        "input file volume: proj.raw\ninput file angles: angles.txt\noutput file: recon.raw\n"
        f"number of projections: {n_views}\nvoxel size (isotropic): 1\nisocenter: {-(size - 1) / 2}\n"
        f"detector element size x (mm): {pitch_mm}\ndetector element size y (mm): {pitch_mm}\n"
        f"number of detectors x: {nu}\nnumber of detectors y: {nv}\nsource to isocenter: 100\n"
        f"isocenter to detector: 60\nvolume size: {size}\ndevice: cpu\n" + extra)
    return cfg


def random_tilted_geometry(rng, n, shape, *, source_mm, detector_mm, jitter_mm, pitch_mm):
    """Arbitrary poses: the source ``source_mm`` out from the origin in ``n`` random directions
    and the detector centre ``detector_mm`` beyond it (each moved by ``jitter_mm`` normal noise),
    its axes tilted a little away from perpendicular; ``pitch_mm = (u, v)``, ``shape = (nv, nu)``."""
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    source = source_mm * dirs + rng.normal(scale=jitter_mm, size=(n, 3))
    detector = -detector_mm * dirs + rng.normal(scale=jitter_mm, size=(n, 3))
    a = np.cross(dirs, rng.normal(size=(n, 3)))
    a /= np.linalg.norm(a, axis=1)[:, None]
    b = np.cross(dirs, a)
    u = pitch_mm[0] * (a + 0.1 * rng.normal(size=(n, 3)))
    v = pitch_mm[1] * (b + 0.1 * rng.normal(size=(n, 3)))
    return Geometry.from_vectors(source, detector, u, v, shape)
