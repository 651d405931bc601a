"""The study's corrected cases: 7 "6 + marker calibration" and 8 "6 + refinement"."""

import json

import pytest

from cbct.study import StudyConfig, default_cases, run_study
from cbct.study.config import config_fingerprint, correction_cases


def test_correction_cases_are_case_6_corrected_and_run_only_when_named():
    six = {c.number: c for c in default_cases()}[6]
    seven, eight = correction_cases()
    assert (seven.number, seven.correction, eight.number, eight.correction) == (7, "markers", 8, "refine")
    for c in (seven, eight):
        assert (c.position_mm, c.orientation_rad, c.pivots) == (six.position_mm, six.orientation_rad, six.pivots)
    assert seven.describe() == six.describe() + " + marker calibration"
    assert [c.number for c in StudyConfig().selected_cases()] == [1, 2, 3, 4, 5, 6]
    assert [c.number for c in StudyConfig(cases=(6, 7, 8)).selected_cases()] == [6, 7, 8]
    # a run without the corrected cases keeps its fingerprint (its partial files resume)
    d = json.dumps(StudyConfig().to_dict(), default=str)
    assert '"markers"' in d and config_fingerprint(StudyConfig()) == config_fingerprint(StudyConfig(cases=None))
    with pytest.raises(ValueError, match="correction"):
        type(six)(9, "x", position_mm=1.0, correction="fiducials")


def test_study_reports_what_each_correction_recovers(tmp_path):
    config = StudyConfig(size=24, views=30, seeds=1, cases=(1, 2, 6, 7, 8), mtf=False, phantom="shepp-logan")
    results = run_study(config, str(tmp_path))
    cases = {c["case"]: c for c in results["cases"]}
    e = {n: c["vs_gold"]["relative_error_percent"]["mean"] for n, c in cases.items()}
    markers = cases[7]["correction_residuals"]
    floor = markers["known_poses_relative_error_percent"]["mean"]  # FDK with the actual poses known exactly
    assert floor < e[2] < e[6]
    assert e[7] < 1.02 * floor  # the marker calibration reaches what exactly known poses give
    assert e[8] < min(e[6], 1.5 * e[2])  # the refinement: within 1.5x of case 2's
    assert markers["residual_source_mm_max"]["mean"] < 0.1 and markers["residual_orientation_deg_max"]["mean"] < 0.05
    assert cases[8]["correction"] == "refine" and "residual_detector_mm_mean" in cases[8]["correction_residuals"]
    report = (tmp_path / "report.md").read_text()
    assert "+ marker calibration" in report and "+ refinement" in report and "over case 2" in report
