"""The sensitivity study (``cbct study``): outputs, and the physics at the default size."""

import csv
import json
import math

import numpy as np
import pytest

from cbct.cli import main
from cbct.study import StudyCase, StudyConfig, load_config, predicted_jitter_mtf, run_study


def test_tiny_study_writes_every_output(tmp_path, capsys):
    out = tmp_path / "study"
    rc = main(["study", "--size", "24", "--views", "40", "--seeds", "2", "--out", str(out), "--quiet"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "case" in printed and "1800 um, 1.2 deg" in printed
    results = json.loads((out / "results.json").read_text())
    assert [c["case"] for c in results["cases"]] == [1, 2, 3, 4, 5, 6]
    case1 = results["cases"][0]
    # the gold standard against itself
    assert case1["vs_gold"]["r"]["mean"] == 1.0 and case1["vs_gold"]["rms"]["mean"] == 0.0
    assert case1["vs_gold"]["rms_eq53"]["mean"] == 0.0 and case1["vs_gold"]["relative_error_percent"]["mean"] == 0.0
    assert case1["vs_phantom"]["r"]["mean"] < 1.0
    for c in results["cases"][1:]:
        assert c["seeds"] == [0, 1] and c["vs_gold"]["r"]["n"] == 2
        assert 0 < c["vs_gold"]["rms"]["mean"] and c["vs_gold"]["r"]["mean"] < 1
        assert len(c["mtf"]["mean"]) == len(results["mtf_frequencies_lp_per_mm"])
    assert results["software"]["warp"] and results["device"]["name"] == "cpu"
    assert results["configuration"]["size"] == 24
    with open(out / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1 + 5 * 2  # case 1 once, the others once per seed
    # eq. 5.3 = conventional RMS / sqrt(number of voxels compared), row by row
    for row in rows:
        assert math.isclose(float(row["vs_gold_rms"]), 0.0) == math.isclose(float(row["vs_gold_rms_eq53"]), 0.0)
    report = (out / "report.md").read_text()
    assert "Table 5-2" in report and "| 6 | 1800 um, 1.2 deg |" in report
    for name in ("slices.png", "error_maps.png", "profiles.png", "mtf.png"):
        assert (out / name).stat().st_size > 1000, name


def test_shared_draws_and_resume(tmp_path):
    """Cases sharing a magnitude share draws (case 3's errors are twice case 2's), and a resumed
    run reuses finished cases bit for bit."""
    config = StudyConfig(size=20, views=30, seeds=1, cases=(1, 2, 3), mtf=False)
    first = run_study(config, str(tmp_path))
    before = {p.name: p.read_bytes() for p in (tmp_path / "partial").iterdir()}
    (tmp_path / "partial" / "case3_seed0.npz").unlink()
    again = run_study(config, str(tmp_path), resume=True)
    after = {p.name: p.read_bytes() for p in (tmp_path / "partial").iterdir()}
    assert after["case2_seed0.npz"] == before["case2_seed0.npz"]  # reused, not recomputed
    assert json.dumps(first["cases"], sort_keys=True) == json.dumps(again["cases"], sort_keys=True)

    from cbct.study import actual_geometry, nominal_scan

    nominal, _ = nominal_scan(config)
    by = {c.number: c for c in config.selected_cases()}
    g2, _ = actual_geometry(by[2], nominal, 0)
    g3, _ = actual_geometry(by[3], nominal, 0)
    np.testing.assert_allclose(g3.source - nominal.source, 2 * (g2.source - nominal.source), atol=1e-12)
    np.testing.assert_allclose(g3.detector - nominal.detector, 2 * (g2.detector - nominal.detector), atol=1e-12)
    assert np.abs(g2.source - nominal.source).max() <= 0.5


def test_study_config_file_and_bad_input(tmp_path, capsys):
    cfg = tmp_path / "study.toml"
    cfg.write_text('[study]\nsize = 24\nviews = 30\n\n[[case]]\nnumber = 7\nname = "detector only"\n'
                   'position_um = 250\norientation_deg = 0.05\n')
    config = load_config(str(cfg), seeds=1)
    assert config.size == 24 and config.seeds == 1
    seven = [c for c in config.case_table if c.number == 7][0]
    assert seven.position_mm == 0.25 and math.isclose(seven.orientation_rad, math.radians(0.05))
    bad = tmp_path / "bad.toml"
    bad.write_text("[study]\nsise = 24\n")
    assert main(["study", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sise" in err[0] and "size" in err[0]
    assert main(["study", "--cases", "1,9", "--out", str(tmp_path / "o")]) == 2
    assert "unknown case" in capsys.readouterr().err
    assert main(["study", "--out", str(tmp_path / "missing" / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(ValueError, match="position_mm"):
        StudyCase(9, "bad", position_mm=-1.0)
    levers = tmp_path / "levers.toml"
    levers.write_text('[[case]]\nnumber = 9\nposition_um = 500\norientation_deg = 0.1\n'
                      'source_lever_mm = 150\ndetector_lever_mm = 300\n')
    nine = [c for c in load_config(str(levers)).case_table if c.number == 9][0]
    assert (nine.source_lever_mm, nine.detector_lever_mm) == (150.0, 300.0)
    assert nine.describe() == "500 um, 0.1 deg (source lever 150 mm, detector lever 300 mm)"
    with pytest.raises(ValueError, match="detector_lever_mm"):
        StudyCase(9, "bad", detector_lever_mm=-5.0)


def test_jitter_prediction_is_a_product_of_sincs():
    from cbct.study import nominal_scan

    nominal, _ = nominal_scan(StudyConfig(size=16, views=8))
    case = StudyCase(2, "x", position_mm=0.5)
    f = np.array([0.0, 0.5, 1.0])
    pred = predicted_jitter_mtf(case, nominal, f)
    c_s, c_d = 520.7 / 1168.4, 647.7 / 1168.4
    expected = [1.0] + [math.sin(2 * math.pi * x * 0.5 * c_s) / (2 * math.pi * x * 0.5 * c_s)
                        * math.sin(2 * math.pi * x * 0.5 * c_d) / (2 * math.pi * x * 0.5 * c_d) for x in f[1:]]
    np.testing.assert_allclose(pred, expected, rtol=1e-9)


def test_jitter_prediction_matches_the_perturbed_rays():
    """Independent of the formula: perturb one pose (rows along x) many times, intersect each
    actual ray through the detector centre with the plane through the isocentre across the
    nominal ray, and average cos(2 pi f shift) over the draws."""
    from cbct.geometry import circular_geometry
    from robots.errors import apply_uniform_errors, draw_unit_errors

    n = 40000
    nominal = circular_geometry(np.full(n, np.pi / 2), 647.7, 1168.4, 0.776, (8, 8))  # ray along -y, u along -x
    case = StudyCase(9, "levers", position_mm=0.5, orientation_rad=math.radians(0.1),
                     source_lever_mm=200.0, detector_lever_mm=300.0)
    actual = apply_uniform_errors(nominal, draw_unit_errors(n, seed=3), case.position_mm, case.orientation_rad,
                                  source_lever_mm=case.source_lever_mm, detector_lever_mm=case.detector_lever_mm)
    ray = nominal.detector[0] - nominal.source[0]
    ray /= np.linalg.norm(ray)
    d = actual.detector - actual.source
    lam = -(actual.source @ ray) / (d @ ray)
    shift = (actual.source + lam[:, None] * d)[:, 0]  # across the ray, in the scan plane
    f = np.array([0.25, 0.5, 0.75, 1.0])
    measured = np.cos(2 * np.pi * f[None, :] * shift[:, None]).mean(axis=0)
    predicted = predicted_jitter_mtf(case, nominal, f)
    without_levers = predicted_jitter_mtf(StudyCase(9, "x", position_mm=0.5, orientation_rad=case.orientation_rad), nominal, f)
    np.testing.assert_allclose(measured, predicted, atol=0.01)
    assert np.all(without_levers - predicted > 0.03)  # the levers' part is well above the sampling noise


@pytest.fixture(scope="module")
def default_study(tmp_path_factory):
    """The study at its default size with one seed (about a minute on two cores)."""
    out = tmp_path_factory.mktemp("default-study")
    return run_study(StudyConfig(seeds=1), str(out))


def test_physics_at_the_default_size(default_study):
    cases = {c["case"]: c for c in default_study["cases"]}
    e = {n: c["vs_gold"]["relative_error_percent"]["mean"] for n, c in cases.items()}
    r = {n: c["vs_gold"]["r"]["mean"] for n, c in cases.items()}
    assert default_study["scan"]["volume_shape"] == [128, 128, 128] and default_study["scan"]["views"] == 360
    # more position error is worse
    assert e[2] < e[3] and e[4] < e[5] and r[2] > r[3] and r[4] > r[5]
    # adding orientation error never helps (the position draws are shared)
    assert e[4] >= e[2] * (1 - 1e-4) and e[5] >= e[3] * (1 - 1e-4)
    # the uncalibrated case is clearly the worst
    assert e[6] > 1.2 * max(e[2], e[3], e[4], e[5]) and r[6] < min(r[2], r[3], r[4], r[5]) - 0.05
    # every error case is worse than none, also against the phantom itself
    assert all(cases[n]["vs_phantom"]["rms"]["mean"] > cases[1]["vs_phantom"]["rms"]["mean"] for n in range(2, 7))


def test_mtf_loss_matches_the_error_distribution(default_study):
    """Independent truth for the whole chain (errors -> projections -> FDK -> eq. 5.1): the MTF
    loss of the position-error cases is the one their uniform ray jitter predicts."""
    freqs = np.asarray(default_study["mtf_frequencies_lp_per_mm"])
    assert default_study["gold_mtf"] is not None
    np.testing.assert_allclose(default_study["gold_mtf"][:6], 1.0, atol=0.05)  # error-free: no loss
    # one seed: the larger case's streaks add modulation noise, so it is held to the lower band
    for n, f_max, tol in ((2, 0.6, 0.06), (3, 0.3, 0.08)):
        c = next(c for c in default_study["cases"] if c["case"] == n)
        band = freqs <= f_max
        measured = np.asarray(c["mtf"]["mean"])[band]
        predicted = np.asarray(c["mtf"]["predicted_from_errors"])[band]
        assert np.all(np.abs(measured - predicted) < tol), (n, measured, predicted)
        assert predicted[-1] < 0.95  # the check has teeth: a real loss is predicted and measured


def test_band_limited_head_keeps_calibrated_r_above_0_99(tmp_path, default_study):
    """Table 5-2's r >= 0.998 came from a clinical head CT volume, band-limited by its scanner and
    ray-marched through its voxels.  Band-limiting the phantom the same way (a Gaussian of
    sigma 1 mm: a head CT's in-plane PSF with 2-5 mm slices) brings the calibrated cases 2-5 to
    r >= 0.99, while the ideal step edges of the default study stay below it."""
    results = run_study(StudyConfig(size=64, seeds=1, cases=(1, 2, 3, 4, 5), projector="raymarch",
                                    phantom_blur_mm=1.0, mtf=False), str(tmp_path))
    r = {c["case"]: c["vs_gold"]["r"]["mean"] for c in results["cases"]}
    e = {c["case"]: c["vs_gold"]["relative_error_percent"]["mean"] for c in results["cases"]}
    sharp = {c["case"]: c["vs_gold"]["r"]["mean"] for c in default_study["cases"]}
    assert all(r[n] >= 0.99 for n in (2, 3, 4, 5)), r
    assert all(r[n] > sharp[n] for n in (2, 3, 4, 5)) and sharp[3] < 0.99, (r, sharp)
    assert e[2] < e[3] and e[4] < e[5] and 0 < e[2]
    with pytest.raises(ValueError, match="phantom_blur_mm: .*raymarch"):
        StudyConfig(phantom_blur_mm=0.5)
    with pytest.raises(ValueError, match="phantom_blur_mm: expected a non-negative"):
        StudyConfig(projector="raymarch", phantom_blur_mm=-1.0)


def test_robot_derived_case_on_the_reachable_arc(tmp_path):
    robot = StudyCase(7, "robots", kind="robot", robot={"dh_residual_mm": 0.05, "dh_residual_deg": 0.005})
    table = (StudyCase(1, "no error"), StudyCase(2, "500 um", position_mm=0.5), robot)
    with pytest.raises(ValueError, match="trajectory = 'arc'"):
        run_study(StudyConfig(size=16, views=20, seeds=1, case_table=table, mtf=False), str(tmp_path / "a"))
    config = StudyConfig(size=24, views=60, seeds=1, case_table=table, mtf=False, trajectory="arc")
    results = run_study(config, str(tmp_path / "b"))
    by = {c["case"]: c for c in results["cases"]}
    errors = by[7]["errors"]
    # the robots' residual errors are real but smaller than Table 5-1's 500 um bounds
    assert 0 < errors["source_error_rms_mm"]["mean"] < 0.5 and 0 < errors["detector_error_rms_mm"]["mean"] < 1.0
    assert 0 < by[7]["vs_gold"]["relative_error_percent"]["mean"]
    assert by[1]["vs_phantom"]["r"]["mean"] > 0.9  # the Parker-weighted short scan itself works
