"""Hostile input and crashes (issue 29): each defect found by a hostile sweep is refused or
handled, and the general rules behind them hold -- integers reaching a kernel are range-checked,
requests that cannot fit are refused up front, outputs and sidecars are one atomic unit, stale
temporaries of killed runs are removed, damaged files give a ValueError naming the file.

Sizes are tiny; nothing here asserts a timing.
"""

from __future__ import annotations

import contextlib
import io as _io
import json
import os
import shutil

import numpy as np
import pytest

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


def one_error_line(result, command):
    """``result`` (status, stdout, stderr) is exit status 2 with exactly one
    ``cbct COMMAND: error:`` line on stderr; returns the message."""
    status, _, err = result
    assert status == 2, (status, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cbct {command}: error: "), err
    assert "Traceback" not in err
    return lines[0][len(f"cbct {command}: error: "):]


# -- the study: --size 1, --cases 1,1, huge --views, damaged partial/ files (items 4, 6, 7, 8) -----
def test_study_refuses_degenerate_sizes_repeated_cases_and_huge_requests_before_any_work(tmp_path):
    from cbct.study import StudyConfig, check_memory, memory_estimate

    out = tmp_path / "out"
    for argv, option in ((["--size", "1"], "--size"), (["--cases", "1,1"], "--cases"),
                         (["--size", "16", "--views", "1000000000"], "--views")):
        message = one_error_line(run_cli(["study", *argv, "--out", str(out), "-q"]), "study")
        assert message.startswith(option + ": "), message
        assert not out.exists()  # nothing written, no partial/gold.npz
    with pytest.raises(ValueError, match="^size: expected at least 8"):
        StudyConfig(size=1)
    with pytest.raises(ValueError, match=r"^cases: case number\(s\) \[2\] given more than once"):
        StudyConfig(cases=(1, 2, 2))
    # the estimate is a lower bound made of the projections' float32 copies: check it by hand
    config = StudyConfig(size=16, views=10, detector=(30, 20))
    assert memory_estimate(config) >= 3 * 10 * 30 * 20 * 4 + 5 * 16**3 * 4
    check_memory(config, available=memory_estimate(config))  # fits exactly: accepted
    with pytest.raises(ValueError, match=r"^views: 10 views of 30 x 20 pixels .* more than the 1\.0 KiB available; use fewer"):
        check_memory(config, available=1024)


def test_study_resume_recomputes_damaged_partial_files(tmp_path):
    """Empty, truncated, bit-flipped and crafted (right fingerprint, wrong content) partial
    files are recomputed on --resume; the results equal those of the undamaged run."""
    from cbct.study import _fingerprint, StudyConfig

    out = tmp_path / "out"
    argv = ["study", "--size", "8", "--views", "8", "--seeds", "1", "--cases", "1,2,3", "--no-mtf", "--device", "cpu",
            "--out", str(out), "-q"]
    assert run_cli(argv)[0] == 0
    first = json.loads((out / "results.json").read_text())
    partial = out / "partial"
    names = sorted(p.name for p in partial.iterdir())
    assert names == ["case1_seed0.npz", "case2_seed0.npz", "case3_seed0.npz", "gold.npz"]
    (partial / "gold.npz").write_bytes(b"")  # EOFError from numpy
    data = (partial / "case1_seed0.npz").read_bytes()
    (partial / "case1_seed0.npz").write_bytes(data[: len(data) // 2])  # zipfile.BadZipFile
    data = bytearray((partial / "case2_seed0.npz").read_bytes())
    data[len(data) // 3] ^= 0xFF  # a bit flip inside the stored arrays (CRC error or wrong values)
    (partial / "case2_seed0.npz").write_bytes(bytes(data))
    config = StudyConfig(size=8, views=8, seeds=1, cases=(1, 2, 3), mtf=False, device="cpu")
    with open(partial / "case3_seed0.npz", "wb") as f:  # the right fingerprint, no record: was a bare KeyError
        np.savez(f, fingerprint=np.array(_fingerprint(config)), centre=np.zeros((8, 8), np.float32))
    status, _, err = run_cli([*argv, "--resume"])
    assert status == 0, err
    second = json.loads((out / "results.json").read_text())
    for a, b in zip(first["cases"], second["cases"]):
        assert a["case"] == b["case"]
        for ref in ("vs_gold", "vs_phantom"):
            for key in ("r", "rms", "relative_error_percent"):
                assert b[ref][key]["mean"] == pytest.approx(a[ref][key]["mean"], rel=1e-6, abs=1e-9), (a["case"], ref, key)
    # the damaged files were replaced by good ones
    with np.load(partial / "case3_seed0.npz") as data:
        assert "record" in data.files
