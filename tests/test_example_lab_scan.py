"""examples/lab_scan_tiff_rtk.py at a small size: counts + flat/dark in a TIFF folder + an RTK
geometry file -> one `cbct backproject` config -> a NRRD that ITK reads with the config's
spacing and origin, and the ball's known value at its known position; a geometry file with fewer
views than images is one line naming it, and nothing is written."""

from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

from cbct.cli import main

pytest.importorskip("tifffile")
pytest.importorskip("nrrd")
pytestmark = pytest.mark.filterwarnings("ignore:builtin type [sS]wig.* has no __module__ attribute:DeprecationWarning")

_spec = importlib.util.spec_from_file_location(
    "lab_scan_tiff_rtk", os.path.join(os.path.dirname(__file__), "..", "examples", "lab_scan_tiff_rtk.py"))
example = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(example)


def test_lab_scan_to_nrrd(tmp_path):
    config = example.simulate(str(tmp_path), views=48, pixels=40, size=24)
    assert len(os.listdir(tmp_path / "projections")) == 48
    assert main(["backproject", config, "--quiet"]) == 0
    result = example.check(str(tmp_path))
    voxel = 0.96 * 64 / 24 * 0.75
    np.testing.assert_allclose(result["spacing"], [voxel] * 3, rtol=1e-5)
    np.testing.assert_allclose(result["origin"], [-(24 - 1) / 2 * voxel] * 3, rtol=1e-5)
    assert result["centre_value"] == pytest.approx(0.02, rel=0.05)  # the ball's attenuation, 1/mm
    # the NRRD says what made it: the version, the command, the config and the geometry understood
    import cbct
    from cbct.volume_formats import read_itk_provenance

    record = read_itk_provenance(tmp_path / "ball.nrrd")
    assert record["cbct_version"] == cbct.__version__ and record["command"] == "cbct backproject"
    with open(config) as f:
        assert record["config_text"] == f.read()
    assert record["geometry"].startswith("48 views from poses geometry.xml")


def test_geometry_file_with_fewer_views_than_images(tmp_path, capsys):
    from cbct.interop import read_rtk_geometry, write_rtk_geometry

    config = example.simulate(str(tmp_path), views=12, pixels=16, size=8)
    g = read_rtk_geometry(tmp_path / "geometry.xml", (16, 16), (1.6, 1.6))
    write_rtk_geometry(tmp_path / "geometry.xml", g[:10])
    assert main(["backproject", config]) == 2
    err = capsys.readouterr().err.strip()
    assert "geometry.xml: 10 projections, expected 12 (one per image)" in err and "\n" not in err
    assert not (tmp_path / "ball.nrrd").exists()
