"""The ``cbct`` command line: one entry point, one module per subcommand.

Each subcommand lives in ``cbct/commands/<name>.py`` and provides

* ``HELP``: a one-line description,
* ``add_arguments(parser)``: its argparse options,
* ``run(args) -> int``: the work; bad input raises ``ValueError``/``OSError`` with a message
  that names the file, key or argument and what was expected.

Errors reach the user as one line on stderr (``cbct NAME: error: ...``) and a non-zero exit
status, never as a traceback (set ``CBCT_DEBUG=1`` to see the traceback).  Running out of
memory is such an error too (with a hint to use ``--memory`` where the command has it).  Ctrl-C (exit 130) and SIGTERM
(exit 143) unwind the command like an error, so every output being written is discarded and
any previous file at its path is kept (outputs are written atomically).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading
import warnings

# name -> module under cbct.commands; modules are imported only when their command runs,
# so `cbct --help` stays fast and one broken command cannot break the others.
COMMANDS = {
    "backproject": "FDK reconstruction from a back-projector config file (dissertation appendix format)",
    "project": "forward-project a volume file or an analytic phantom with a back-projector config's geometry",
    "phantom": "write a Shepp-Logan, sine-wave or ball phantom volume",
    "study": "positioning-error sensitivity study (dissertation chapter 5)",
    "calibrate": "simulate and fit a robot calibration (dissertation chapter 2)",
    "refine": "marker-free correction of each view's pose from the projections (writes a pose file)",
    "plan": "order views for the shortest imaging time (dissertation chapter 4)",
    "preprocess": "detector counts with flat/dark fields, bad pixels, crop, binning -> line integrals (from a config)",
}

EXIT_INPUT_ERROR = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143


class Terminated(BaseException):
    """Raised in the main thread on SIGTERM, so that ``with`` blocks (atomic writers) clean up."""


def _raise_terminated(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def _sigterm_unwinds():
    """SIGTERM raises :class:`Terminated` while the command runs (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _warnings_as_lines(prefix: str):
    """Python warnings (e.g. FDK's short-scan warning) reach the user as one line each,
    ``cbct NAME: warning: ...``, once per distinct message, without the source line."""
    seen: set[str] = set()

    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message).strip()
        text = text.splitlines()[0] if text else category.__name__
        if text not in seen:
            seen.add(text)
            print(f"{prefix}: warning: {text}", file=sys.stderr, flush=True)

    with warnings.catch_warnings():
        warnings.simplefilter("always")  # every distinct message once (deduplicated above), also in-process reruns
        warnings.showwarning = show
        yield


def _available() -> dict[str, str]:
    """Commands whose module exists in this installation."""
    from importlib.util import find_spec

    return {name: help_ for name, help_ in COMMANDS.items() if find_spec(f"cbct.commands.{name}") is not None}


class _UsageError(ValueError):
    """A command-line usage error (reported as one line, like every other input error)."""


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of printing usage + message and exiting, so a bad option
    or ``choices=`` value gives the same one-line error as any other bad input."""

    def error(self, message):
        raise _UsageError(f"{message} (see '{self.prog} --help')")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="cbct", description="Robotic cone-beam CT toolkit")
    parser.add_argument("--version", action="version", version=f"cbct {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, help_ in _available().items():
        module = importlib.import_module(f"cbct.commands.{name}")
        p = sub.add_parser(name, help=help_, description=getattr(module, "HELP", help_))
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def _argv_command(argv: list[str]) -> str | None:
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def _memory_hint(args) -> str:
    """The advice after an out-of-memory error: ``--memory`` only for a command that has it."""
    if args is None or not hasattr(args, "memory"):
        return "; use smaller inputs (this command has no --memory option)"
    if args.memory is None:
        return "; use --memory SIZE to bound the memory used"
    return "; give a smaller --memory SIZE"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("CBCT_DEBUG", "") not in ("", "0")
    name = _argv_command(argv) or "cbct"
    prefix = "cbct" if name == "cbct" else f"cbct {name}"
    args = None
    try:
        with _sigterm_unwinds(), _warnings_as_lines(prefix):
            parser = build_parser()
            args, extra = parser.parse_known_args(argv)
            if extra:  # argparse would point at 'cbct --help' even after a command
                raise _UsageError(f"unrecognized arguments: {' '.join(extra)} (see '{prefix} --help')")
            if args.command is None:
                parser.print_help(sys.stderr)
                return EXIT_INPUT_ERROR
            return int(args._module.run(args) or 0)
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Terminated:
        print(f"{prefix}: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except MemoryError as exc:
        if debug:
            raise
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else "allocation failed"
        print(f"{prefix}: error: out of memory ({detail}){_memory_hint(args)}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except (ValueError, OSError, KeyError, RuntimeError) as exc:
        if debug:
            raise
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, RuntimeError) and hasattr(exc, "detail"):
            # cbct.streaming.DeviceMemoryError: what failed, then the fix in this command's words
            message = f"{exc.detail}{_memory_hint(args)}"
        elif isinstance(exc, OSError) and getattr(exc, "filename", None):
            # "FILE: No such file or directory", not "[Errno 2] No such file or directory: 'FILE'"
            message = f"{exc.filename}: {exc.strerror}" if exc.strerror else (
                message if str(exc.filename) in message else f"{exc.filename}: {message}")
        print(f"{prefix}: error: {message}", file=sys.stderr)
        return EXIT_INPUT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
