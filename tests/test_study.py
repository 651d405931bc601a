"""The sensitivity study (``cbct study``): outputs, and the physics at the default size."""

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from cbct.cli import main
from cbct.study import METRIC_NAMES, StudyCase, StudyConfig, load_config, predicted_jitter_mtf, run_study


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
    assert {(row["noise_i0"], row["noise_electronic_sigma"]) for row in rows} == {("", "")}  # noise-free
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


def test_detector_shape_is_rows_then_columns_in_the_api_and_columns_first_in_files_and_options(tmp_path, capsys):
    """StudyConfig.detector is the API's (nv, nu); a study TOML's detector = [nu, nv] and the
    command line's --detector NU NV take columns first, as they say."""
    from cbct.study import config_fingerprint, detector_covering, nominal_scan

    geometry, grid = nominal_scan(StudyConfig(size=16, views=4, detector=(20, 30)))
    assert geometry.shape == (20, 30) and (geometry.nv, geometry.nu) == (20, 30)
    # the covering detector of a wide, flat grid is wider than tall: (nv, nu) with nv < nu
    nv, nu = detector_covering(grid.__class__((4, 64, 64), 1.0), 600.0, 1000.0, (1.0, 1.0), 0)
    assert nv < nu
    toml = tmp_path / "study.toml"
    toml.write_text("[study]\ndetector = [30, 20]\n")
    assert load_config(str(toml)).detector == (20, 30)
    assert config_fingerprint(load_config(str(toml))) == config_fingerprint(StudyConfig(detector=(20, 30)))
    toml.write_text("[study]\ndetector = [30]\n")
    with pytest.raises(ValueError, match=r"study\.toml: \[study\] detector: expected \[nu, nv\], two positive integers "
                                         r"\(columns first\), got \(30,\)$"):
        load_config(str(toml))
    with pytest.raises(ValueError, match=r"^detector: expected two positive integers \(nv, nu\), got \(0, 5\)$"):
        StudyConfig(detector=(0, 5))
    assert main(["study", "--detector", "30", "0", "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip().endswith(
        "--detector: expected two positive integers NU NV (columns, then rows), got 30 0")
    # columns first on the command line: the memory check names 3000000 columns of 20 rows
    assert main(["study", "--detector", "3000000", "20", "--out", str(tmp_path / "o")]) == 2
    assert "views of 3000000 x 20 pixels" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["study", "--help"])
    assert "detector columns, then rows -- columns first" in " ".join(capsys.readouterr().out.split())


def test_ordering_verdict_weighs_the_seed_spread():
    """The report's ordering checks: a difference beyond two standard errors of the difference
    of the means decides; within them the seeds cannot tell; one seed decides by the means;
    equal means satisfy a non-strict claim only."""
    from cbct.study import ordering_verdict

    def summary(mean, std, n):
        return {"mean": mean, "std": std, "n": n}

    # se = sqrt(0.1^2 / 4 + 0.1^2 / 4) = 0.0707: a 0.2 gap is beyond 2 se (0.141), 0.1 is not
    assert ordering_verdict(summary(1.0, 0.1, 4), summary(1.2, 0.1, 4)) == "holds"
    assert ordering_verdict(summary(1.2, 0.1, 4), summary(1.0, 0.1, 4)) == "does not hold"
    assert ordering_verdict(summary(1.0, 0.1, 4), summary(1.1, 0.1, 4)).startswith("is within the seeds' spread")
    assert "2 s.e. = 0.141" in ordering_verdict(summary(1.0, 0.1, 4), summary(1.1, 0.1, 4))
    assert ordering_verdict(summary(1.0, 0.0, 1), summary(1.0001, 0.0, 1)) == "holds"
    assert ordering_verdict(summary(1.0, 0.0, 1), summary(1.0, 0.0, 1)) == "does not hold"
    assert ordering_verdict(summary(1.0, 0.0, 1), summary(1.0, 0.0, 1), strict=False) == "holds"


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


@pytest.mark.parametrize("levers", [dict(source_lever_mm=200.0, detector_lever_mm=300.0), dict(pivots="robots")])
def test_jitter_prediction_matches_the_perturbed_rays(levers):
    """Independent of the formula: perturb one pose (rows along x) many times, intersect each
    actual ray through the detector centre with the plane through the isocentre across the
    nominal ray, and average cos(2 pi f shift) over the draws; with explicit levers and with the
    robots' own pivots (UTR rotary-stage axis, PA-10 wrist centre)."""
    from cbct.geometry import circular_geometry
    from cbct.study.errors import apply_uniform_errors
    from robots.errors import draw_unit_errors

    n = 40000
    nominal = circular_geometry(np.full(n, np.pi / 2), 647.7, 1168.4, 0.776, (8, 8))  # ray along -y, u along -x
    case = StudyCase(9, "levers", position_mm=0.5, orientation_rad=math.radians(0.1), **levers)
    actual = apply_uniform_errors(nominal, draw_unit_errors(n, seed=3), case.position_mm, case.orientation_rad,
                                  source_lever_mm=case.source_lever_mm, detector_lever_mm=case.detector_lever_mm,
                                  pivots=case.pivots)
    ray = nominal.detector[0] - nominal.source[0]
    ray /= np.linalg.norm(ray)
    d = actual.detector - actual.source
    lam = -(actual.source @ ray) / (d @ ray)
    shift = (actual.source + lam[:, None] * d)[:, 0]  # across the ray, in the scan plane
    f = np.array([0.25, 0.5, 0.75, 1.0])
    measured = np.cos(2 * np.pi * f[None, :] * shift[:, None]).mean(axis=0)
    predicted = predicted_jitter_mtf(case, nominal, f)
    without_levers = predicted_jitter_mtf(StudyCase(9, "x", position_mm=0.5, orientation_rad=case.orientation_rad,
                                                    pivots="self"), nominal, f)
    np.testing.assert_allclose(measured, predicted, atol=0.01)
    assert np.all(without_levers - predicted > 0.015)  # the levers' part is well above the sampling noise (~0.004)


def test_robot_pivots_move_focal_spot_and_detector_by_their_levers():
    """A known rotation about the world z axis moves the focal spot and the detector centre by
    angle x lever: 213.6 mm (UTR rotary-stage axis to the focal spot) and 170 mm (PA-10 wrist
    centre to the detector centre), and a ray through the isocentre by the expected amount."""
    from cbct.geometry import circular_geometry
    from cbct.study.errors import apply_uniform_errors
    from robots.errors import UnitPoseErrors, end_effector_levers

    nominal = circular_geometry([np.pi / 2, 0.0], 647.7, 1168.4, 0.776, (8, 8))  # source above, then lateral
    s_lever, d_lever = end_effector_levers(nominal.source, nominal.detector, -nominal.normal)
    np.testing.assert_allclose(np.linalg.norm(s_lever, axis=1), math.hypot(200.0, 75.0), rtol=1e-12)
    np.testing.assert_allclose(d_lever, 170.0 * -nominal.normal, atol=1e-12)
    np.testing.assert_allclose(s_lever[:, 1], 0.0, atol=1e-9)  # horizontal: the theta3 axis is vertical
    angle = 1e-3
    zero = np.zeros((2, 3))
    turn = np.tile([0.0, 0.0, 1.0], (2, 1))  # about world z only, the full bound
    unit = UnitPoseErrors(zero, turn, zero, turn)
    actual = apply_uniform_errors(nominal, unit, 0.0, angle, pivots="robots")
    expected_s = np.cross([0.0, 0.0, angle], s_lever)  # small rotation: omega x lever
    expected_d = np.cross([0.0, 0.0, angle], d_lever)
    np.testing.assert_allclose(actual.source - nominal.source, expected_s, atol=0.5 * angle**2 * 214)
    np.testing.assert_allclose(actual.detector - nominal.detector, expected_d, atol=0.5 * angle**2 * 170)
    # view 0 (source straight above, ray along -y): the ray through the isocentre moves along x by
    # c_s dx_s + c_d dx_d, c_s = 520.7/1168.4, c_d = 647.7/1168.4
    d = actual.detector[0] - actual.source[0]
    lam = -actual.source[0, 1] / d[1]
    shift = actual.source[0, 0] + lam * d[0]
    want = 520.7 / 1168.4 * expected_s[0, 0] + 647.7 / 1168.4 * expected_d[0, 0]
    assert abs(want) > 0.05  # 1 mrad moves it by about a tenth of a millimetre (here the detector's part)
    assert shift == pytest.approx(want, rel=1e-3)


@pytest.fixture(scope="module")
def default_study(tmp_path_factory):
    """A CI-sized study of the default physics (the life-size head band-limited by sigma 0.5 mm,
    the robots' pivots, 360 views, the reference pitch) on a 64 x 64 x 16 grid, two seeds."""
    out = tmp_path_factory.mktemp("default-study")
    return run_study(StudyConfig(size=64, slices=16, seeds=2), str(out))


def test_physics_at_the_default_size(default_study):
    cases = {c["case"]: c for c in default_study["cases"]}
    e = {n: c["vs_gold"]["relative_error_percent"]["mean"] for n, c in cases.items()}
    r = {n: c["vs_gold"]["r"]["mean"] for n, c in cases.items()}
    assert default_study["scan"]["volume_shape"] == [16, 64, 64] and default_study["scan"]["views"] == 360
    assert default_study["scan"]["detector"][1] > 800  # (nv, nu): the whole head across, not just the 32 mm grid
    # more position error is worse, and adding orientation error never helps (paired draws)
    assert e[2] < e[3] and e[4] < e[5] and r[2] > r[3] and r[4] > r[5]
    assert e[4] > e[2] and e[5] > e[3]
    # the ratios of Table 5-2, direction and rough size: position doubled doubles e (linear regime),
    # 0.1 deg about the robots' pivots adds a visible share, case 4 < case 3, case 6 far the worst
    assert 1.7 < e[3] / e[2] < 2.5, e
    assert 1.03 < e[4] / e[2] < 1.6, e
    assert e[4] < e[3] and e[6] > 2.5 * e[5], e
    # every error case is worse than none, also against the phantom itself
    assert all(cases[n]["vs_phantom"]["rms"]["mean"] > cases[1]["vs_phantom"]["rms"]["mean"] for n in range(2, 7))
    # the report puts the ratios beside Table 5-2's and decides orderings on paired differences
    from cbct.study.report import ratio_table

    rows = {row["ratio"]: row for row in ratio_table(default_study)}
    assert rows["e(c3)/e(c2)"]["within"] and rows["e(c3)/e(c2)"]["n"] == 2


def test_mtf_loss_matches_the_error_distribution(default_study):
    """Independent truth for the whole chain (errors -> projections -> FDK -> eq. 5.1): the MTF
    of the position-error cases is the error-free one times the loss their ray jitter predicts."""
    freqs = np.asarray(default_study["mtf_frequencies_lp_per_mm"])
    assert default_study["gold_mtf"] is not None
    np.testing.assert_allclose(default_study["gold_mtf"][:6], 1.0, atol=0.05)  # error-free: no loss
    # two seeds: the larger case's streaks add modulation noise, so it is held to the lower band
    for n, f_max, tol in ((2, 0.6, 0.07), (3, 0.3, 0.08)):
        c = next(c for c in default_study["cases"] if c["case"] == n)
        band = freqs <= f_max
        measured = np.asarray(c["mtf"]["mean"])[band]
        predicted = np.asarray(c["mtf"]["predicted_from_errors"])[band]
        assert np.all(np.abs(measured - predicted) < tol), (n, measured, predicted)
        assert predicted[-1] < 0.95  # the check has teeth: a real loss is predicted and measured


def test_band_limited_head_keeps_calibrated_r_above_0_99(tmp_path):
    """Table 5-2's r >= 0.998 came from a clinical head CT volume, band-limited by its scanner and
    ray-marched through its voxels.  Band-limiting the Shepp-Logan phantom the same way (a
    Gaussian of sigma 1 mm) brings the calibrated cases to r >= 0.99, while its ideal step edges
    stay below it."""
    blurred = run_study(StudyConfig(size=64, seeds=1, cases=(1, 2, 3), projector="raymarch", phantom="shepp-logan",
                                    phantom_blur_mm=1.0, mtf=False), str(tmp_path / "blurred"))
    sharp = run_study(StudyConfig(size=64, seeds=1, cases=(1, 3), phantom="shepp-logan", mtf=False),
                      str(tmp_path / "sharp"))
    r = {c["case"]: c["vs_gold"]["r"]["mean"] for c in blurred["cases"]}
    e = {c["case"]: c["vs_gold"]["relative_error_percent"]["mean"] for c in blurred["cases"]}
    r_sharp = {c["case"]: c["vs_gold"]["r"]["mean"] for c in sharp["cases"]}
    assert all(r[n] >= 0.99 for n in (2, 3)), r
    assert r[3] > r_sharp[3] and r_sharp[3] < 0.99, (r, r_sharp)
    assert e[2] < e[3] and 0 < e[2]
    assert StudyConfig(phantom="shepp-logan").phantom_blur_mm == 0.0 and StudyConfig().phantom_blur_mm == 0.5
    with pytest.raises(ValueError, match="phantom_blur_mm: expected a non-negative"):
        StudyConfig(projector="raymarch", phantom="shepp-logan", phantom_blur_mm=-1.0)
    with pytest.raises(ValueError, match="phantom: expected one of head, shepp-logan"):
        StudyConfig(phantom="forbild")


def test_band_limit_adds_the_psf_variance_on_the_detector():
    """Independent truth for the detector-side band limit: a small ball's projection, summed over
    the rows, is its volume's marginal along u, proportional to r^2 - x^2 (magnified by M), of
    variance M^2 r^2 / 5; blurring the object by a Gaussian of sigma adds M^2 sigma^2 (variances
    of independent blurs add)."""
    from cbct.geometry import circular_geometry
    from cbct.study.scan import band_limit
    from phantoms import ball

    radius, sigma = 0.4, 1.0
    g = circular_geometry([0.0], 647.7, 1168.4, (0.05, 0.5), (41, 401))  # 20 mm square: +-5.5 blurred sigmas
    sharp = ball(radius).line_integrals(g, device="cpu")
    blurred = band_limit(sharp.copy(), g, sigma)
    m = 1168.4 / 647.7
    u = (np.arange(401) - 200) * 0.05

    def variance(p):
        profile = p[0].sum(axis=0)
        return float(np.sum(profile * u**2) / np.sum(profile))

    assert variance(sharp) == pytest.approx(m**2 * radius**2 / 5, rel=0.06)  # pixel-centre sampling of 0.7 mm
    assert variance(blurred) - variance(sharp) == pytest.approx(m**2 * sigma**2, rel=0.01)
    assert blurred.sum() == pytest.approx(sharp.sum(), rel=1e-3)  # a blur keeps the integral


def test_paired_verdicts_on_constructed_data():
    """Orderings are decided on per-seed differences: a consistent small gain over seeds that
    vary a lot between them holds (an unpaired test could not tell); a gain of no consistent
    sign is within the spread; one seed decides by the sign."""
    from cbct.study import ordering_verdict
    from cbct.study.report import paired_verdict

    a = np.array([1.0, 2.0, 3.0, 4.0])
    b = a + np.array([0.10, 0.12, 0.11, 0.09])  # every seed worse by about 0.1
    v = paired_verdict(a, b)
    assert v["verdict"] == "holds" and v["n"] == 4 and v["mean"] == pytest.approx(0.105)
    unpaired = ordering_verdict({"mean": a.mean(), "std": a.std(ddof=1), "n": 4},
                                {"mean": b.mean(), "std": b.std(ddof=1), "n": 4})
    assert unpaired.startswith("is within")  # what the pairing buys
    assert paired_verdict(a, a + np.array([0.1, -0.1, 0.05, -0.06]))["verdict"] == "within the spread"
    assert paired_verdict(b, a)["verdict"] == "does not hold"
    assert paired_verdict([1.0], [1.5])["verdict"] == "holds" and paired_verdict([1.0], [1.0])["verdict"] == "does not hold"
    assert paired_verdict(a, a, strict=False)["verdict"] == "holds"
    with pytest.raises(ValueError, match="equal-length"):
        paired_verdict([1.0, 2.0], [1.0])


def test_one_seed_orderings_say_they_are_untested():
    """With one seed the report's orderings rest on the sign of one difference each, and say so;
    with several seeds the note is absent."""
    from cbct.study.report import _orderings

    def results(*per_case):
        return {"cases": [{"case": n, "per_seed_vs_gold": {"relative_error_percent": es},
                           "vs_gold": {"relative_error_percent": {"mean": float(np.mean(es))}}}
                          for n, es in per_case]}

    one = _orderings(results((2, [1.0]), (3, [2.0])))
    assert "difference +1 (one seed): holds" in one[0] and "no spread to test against" in one[-1]
    two = _orderings(results((2, [1.0, 1.1]), (3, [2.0, 2.3])))
    assert "sd over 2 seeds" in two[0] and "no spread" not in two[-1]


def test_ratio_table_and_linear_predictions_on_constructed_results():
    from cbct.study.report import TABLE_5_2_RATIOS, linear_ratio_predictions, ratio_table

    def case(n, es, vp, vo):
        return {"case": n, "per_seed_vs_gold": {"relative_error_percent": es},
                "vs_gold": {"relative_error_percent": {"mean": float(np.mean(es))}},
                "ray_shift_variance": {"position_mm2": vp, "orientation_mm2": vo}}

    results = {"cases": [case(2, [1.0, 2.0], 1.0, 0.0), case(3, [2.0, 4.0], 4.0, 0.0), case(4, [1.5, 3.0], 1.0, 1.0),
                         case(5, [2.2, 4.4], 4.0, 1.0), case(6, [11.0, 22.0], 12.96, 144.0)]}
    rows = {r["ratio"]: r for r in ratio_table(results)}
    assert rows["e(c3)/e(c2)"]["ours"] == pytest.approx(2.0) and rows["e(c3)/e(c2)"]["sd"] == 0.0
    assert rows["e(c6)/e(c5)"]["ours"] == pytest.approx(5.0)
    assert rows["e(c3)/e(c2)"]["within"] and rows["e(c4)/e(c2)"]["within"]  # 1.5 vs 1.41
    assert rows["e(c5)/e(c3)"]["theirs"] == pytest.approx(TABLE_5_2_RATIOS[(5, 3)])
    linear = linear_ratio_predictions(results)
    assert linear[(3, 2)] == pytest.approx(2.0) and linear[(4, 2)] == pytest.approx(math.sqrt(2.0))
    assert linear[(6, 5)] == pytest.approx(math.sqrt(156.96 / 5.0))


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


# -- photon noise (noise_i0) --------------------------------------------------------------------

# the noise tests keep the small Shepp-Logan phantom they were written for: its rays keep most of
# the photons (a life-size head absorbs about 98 % at 0.02/mm of water), so i0 maps simply to counts
TINY = dict(size=24, views=40, seeds=2, phantom="shepp-logan")


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """The tiny study noise-free, and with photon noise at i0 = 1e4 and 1e12 (a few seconds each)."""
    runs = {}
    for name, i0 in (("clean", None), ("noisy", 1e4), ("huge", 1e12)):
        out = tmp_path_factory.mktemp(f"tiny-{name}")
        runs[name] = (run_study(StudyConfig(**TINY, noise_i0=i0), str(out)), out)
    return runs


def _case1_rms(tmp_path, name, **noise):
    # the small Shepp-Logan phantom: its rays keep about i0 counts (the test's premise); a head's do not
    config = StudyConfig(size=24, views=40, seeds=1, cases=(1,), mtf=False, phantom="shepp-logan", **noise)
    return run_study(config, str(tmp_path / name))["cases"][0]["vs_gold"]["rms"]["mean"], config


def test_noise_floor_scales_as_one_over_sqrt_i0(tmp_path):
    """Quantum noise: the variance of a line integral is 1 / counts, FDK is linear, so case 1's
    RMS error against the noise-free gold standard halves when i0 quadruples; Gaussian
    electronic noise of sigma^2 = i0 counts (about the counts here) doubles the variance; and the
    level is that of FDK applied to Gaussian noise of the documented variance
    ``expected_variance(D p, i0) / D^2`` (drawn here independently of the study's noise code)."""
    from cbct import fdk, metrics
    from cbct.noise import expected_variance
    from cbct.study import _phantom, nominal_scan

    rms1, config = _case1_rms(tmp_path, "a", noise_i0=1e4)
    rms4, _ = _case1_rms(tmp_path, "b", noise_i0=4e4)
    assert rms1 > 0 and rms1 / rms4 == pytest.approx(2.0, rel=0.1), (rms1, rms4)  # i0 ignored: 1; 1/i0 scaling: 4
    rms_e, _ = _case1_rms(tmp_path, "c", noise_i0=1e4, noise_electronic_sigma=100.0)
    assert 1.33 < rms_e / rms1 < 1.52, (rms_e, rms1)  # sqrt(1 + sigma^2 / counts), counts = i0 exp(-D p) ~ 0.94-1 i0

    nominal, grid = nominal_scan(config)
    phantom, _ = _phantom(config, grid, "cpu")
    p = phantom.line_integrals(nominal, device="cpu").astype(np.float64)
    density = config.noise_density
    sd = np.sqrt(expected_variance(density * p, 1e4)) / density
    noise = (np.random.default_rng(11).standard_normal(p.shape) * sd).astype(np.float32)
    rec = fdk(noise, nominal, grid, filter=config.filter, device="cpu")
    mask = metrics.fov_mask(grid, nominal, margin_px=1.0)
    predicted = metrics.rms_error(rec, np.zeros_like(rec), mask=mask)
    assert rms1 == pytest.approx(predicted, rel=0.05), (rms1, predicted)


def test_huge_i0_matches_the_noise_free_study(tiny_runs):
    clean, _ = tiny_runs["clean"]
    huge, _ = tiny_runs["huge"]
    assert clean["noise"] is None and clean["configuration"]["noise_i0"] is None
    assert huge["noise"]["i0"] == 1e12
    for c, h in zip(clean["cases"], huge["cases"]):
        assert c["case"] == h["case"]
        for k in METRIC_NAMES:
            assert h["vs_phantom"][k]["mean"] == pytest.approx(c["vs_phantom"][k]["mean"], rel=1e-4, abs=1e-6), (c["case"], k)
            if c["case"] != 1:
                assert h["vs_gold"][k]["mean"] == pytest.approx(c["vs_gold"][k]["mean"], rel=1e-4, abs=1e-6), (c["case"], k)
        np.testing.assert_allclose(h["mtf"]["mean"], c["mtf"]["mean"], atol=1e-3)
    case1 = huge["cases"][0]["vs_gold"]
    # the noise floor at 1e12 photons: tiny but present, for every seed
    assert case1["r"]["n"] == 2 and case1["r"]["mean"] > 1 - 1e-7
    assert 0 < case1["rms"]["mean"] < 1e-3 * clean["cases"][1]["vs_gold"]["rms"]["mean"]


def test_noise_is_shared_by_every_case_and_reproducible(tiny_runs, tmp_path):
    """Common random numbers: at a seed every case carries the same noise, so (FDK being linear)
    a case's noisy minus noise-free reconstruction is case 1's noisy one minus the gold standard;
    the noise differs between seeds; the same seed gives the same results."""
    noisy, noisy_dir = tiny_runs["noisy"]
    _, clean_dir = tiny_runs["clean"]

    def centre(folder, case, seed):
        with np.load(folder / "partial" / f"case{case}_seed{seed}.npz") as d:
            return d["centre"].astype(np.float64)

    gold = centre(clean_dir, 1, 0)  # the error-free case of the noise-free run is the gold standard
    for seed in (0, 1):
        floor = centre(noisy_dir, 1, seed) - gold
        assert np.abs(floor).max() > 0.1
        for case in (2, 3, 6):
            np.testing.assert_allclose(centre(noisy_dir, case, seed) - centre(clean_dir, case, seed), floor, atol=1e-5)
    assert np.abs((centre(noisy_dir, 1, 0) - gold) - (centre(noisy_dir, 1, 1) - gold)).max() > 0.1
    assert [c["seeds"] for c in noisy["cases"]] == [[0, 1]] * 6
    with open(noisy_dir / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 * 2  # case 1 once per seed too
    assert {(float(row["noise_i0"]), float(row["noise_electronic_sigma"])) for row in rows} == {(1e4, 0.0)}
    again = run_study(StudyConfig(**TINY, noise_i0=1e4), str(tmp_path / "again"))
    assert json.dumps(again["cases"], sort_keys=True) == json.dumps(noisy["cases"], sort_keys=True)
    from cbct.study import noise_seed

    assert len({noise_seed(0), noise_seed(1), noise_seed(0, "mtf"), 0, 1}) == 5


def test_noisy_resume_does_not_reuse_noise_free_results(tiny_runs, tmp_path):
    clean_config = StudyConfig(size=24, views=40, seeds=1, cases=(1, 2), mtf=False)
    run_study(clean_config, str(tmp_path))
    noisy_config = dataclasses.replace(clean_config, noise_i0=1e4)
    noisy = run_study(noisy_config, str(tmp_path), resume=True)
    assert noisy["cases"][0]["vs_gold"]["rms"]["mean"] > 0  # not the noise-free case 1 (RMS 0)
    fresh = run_study(noisy_config, str(tmp_path / "fresh"))
    assert json.dumps(noisy["cases"], sort_keys=True) == json.dumps(fresh["cases"], sort_keys=True)
    before = (tmp_path / "partial" / "case2_seed0.npz").read_bytes()
    again = run_study(noisy_config, str(tmp_path), resume=True)
    assert (tmp_path / "partial" / "case2_seed0.npz").read_bytes() == before  # noisy partials are reused
    assert json.dumps(again["cases"], sort_keys=True) == json.dumps(fresh["cases"], sort_keys=True)
    # another i0 or electronic sigma is another run
    louder = run_study(dataclasses.replace(noisy_config, noise_electronic_sigma=100.0), str(tmp_path), resume=True)
    assert louder["cases"][0]["vs_gold"]["rms"]["mean"] > 1.3 * noisy["cases"][0]["vs_gold"]["rms"]["mean"]


@pytest.mark.parametrize("argv, option", [
    (["--noise-i0", "0"], "--noise-i0"),
    (["--noise-i0", "-100"], "--noise-i0"),
    (["--noise-i0", "nan"], "--noise-i0"),
    (["--noise-i0", "1e19"], "--noise-i0"),
    (["--noise-i0", "1e4", "--electronic-sigma", "-1"], "--electronic-sigma"),
    (["--electronic-sigma", "3"], "--electronic-sigma"),
    (["--noise-i0", "1e4", "--noise-density", "0"], "--noise-density"),
    (["--noise-density", "0.1"], "--noise-density"),
])
def test_bad_noise_options_are_one_line_errors(tmp_path, capsys, argv, option):
    assert main(["study", "--size", "16", "--views", "8", *argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{option}: " in err[0], err
    if argv == ["--electronic-sigma", "3"]:
        assert "--noise-i0" in err[0]
    assert not (tmp_path / "o").exists()  # refused before any work


def test_noise_in_config_files_and_the_api(tmp_path):
    cfg = tmp_path / "noisy.toml"
    cfg.write_text("[study]\nsize = 24\nnoise_i0 = 5e4\nnoise_electronic_sigma = 2.5\n")
    config = load_config(str(cfg))
    assert (config.noise_i0, config.noise_electronic_sigma, config.noise_density) == (5e4, 2.5, 0.02)
    bad = tmp_path / "bad.toml"
    bad.write_text("[study]\nnoise_i0 = 0\n")
    with pytest.raises(ValueError, match=r"bad.toml: noise_i0: expected"):
        load_config(str(bad))
    with pytest.raises(ValueError, match="noise_electronic_sigma: only used with noise_i0"):
        StudyConfig(noise_electronic_sigma=1.0)
    lone = tmp_path / "lone.toml"
    lone.write_text("[study]\nnoise_density = 0.03\n")  # would be ignored without noise_i0
    with pytest.raises(ValueError, match=r"lone.toml: noise_density: only used with noise_i0"):
        load_config(str(lone))
    assert StudyConfig(noise_i0=1e4, noise_density=0.03).noise_density == 0.03
    with pytest.raises(ValueError, match="noise_electronic_sigma: expected a non-negative"):
        StudyConfig(noise_i0=1e4, noise_electronic_sigma=-1.0)
    with pytest.raises(ValueError, match="noise_i0: expected"):
        StudyConfig(noise_i0=True)


def test_the_report_tells_of_the_noise(tiny_runs):
    noisy, out = tiny_runs["noisy"]
    report = (out / "report.md").read_text()
    assert "Photon noise" in report and "i0 = 10000 photons per pixel" in report and "0.02/mm" in report
    case1 = next(line for line in report.splitlines() if line.startswith("- Case 1 "))
    assert "noise floor" in case1 and "gold standard itself" not in report
    case2 = next(line for line in report.splitlines() if line.startswith("- Case 2 "))
    assert "x the noise floor's" in case2
    assert "the prediction ignores it" in report and "noise-free; case 1 is the noise floor" in report
    results = json.loads((out / "results.json").read_text())
    assert results["noise"]["i0"] == 1e4 and results["noise"]["electronic_sigma"] == 0.0
    assert results["configuration"]["noise_i0"] == 1e4 and results["configuration"]["noise_electronic_sigma"] == 0.0
    clean, clean_out = tiny_runs["clean"]
    assert "gold standard itself" in (clean_out / "report.md").read_text()
