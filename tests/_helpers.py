"""Helpers several test files share (tests/ is on sys.path when pytest collects them)."""

from __future__ import annotations

import contextlib
import io as _io
import os
from importlib import metadata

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
