"""A small stderr progress bar for the ``progress(done, total)`` callbacks of the core functions.

Behaviour (chosen so logs stay clean):

* on a terminal, the bar redraws in place (``\\r``) at most every ``min_interval_s``:
  ``label [#########.........]  45%  164/364  12.3 s, ~15 s left``;
* when stderr is not a terminal (a log file, a pipe, a test's captured stderr) nothing is
  drawn while working, and :meth:`ProgressBar.close` writes one final line
  ``label: 364/364 in 27.5 s``;
* ``enabled=False`` (the CLI's ``--quiet``) writes nothing at all.

``done`` may restart from 0 for a new ``total`` (e.g. a second stage); the bar follows.

Work that runs in stages (FDK filters every view, then backprojects every view into each
z-slab) counts all of it in ``done``/``total`` so the bar and the time left are right, and
describes where it is with ``stage=`` text (``progress(done, total, stage="filtered 164/364
views")``), which the bar shows in place of ``done/total``.  The core functions pass
``stage=`` only to callables with a true ``takes_stage`` attribute (as :class:`ProgressBar`),
so a plain ``progress(done, total)`` function keeps working.
"""

from __future__ import annotations

import sys
import time

__all__ = ["ProgressBar"]


class ProgressBar:
    """Callable ``progress(done, total)`` that draws a bar on stderr.

    Parameters
    ----------
    label : text in front of the bar.
    enabled : False writes nothing.
    stream : where to write (default ``sys.stderr`` at call time).
    interactive : force the terminal behaviour on/off (default: ``stream.isatty()``).
    width : bar width in characters.
    min_interval_s : minimum time between redraws on a terminal (s).

    Calling ``bar(done, total, stage="...")`` shows the stage text instead of ``done/total``
    (see the module docstring).

    Use as a context manager (``with ProgressBar("fdk") as bar: fdk(..., progress=bar)``), or
    call :meth:`close` when done.
    """

    takes_stage = True

    def __init__(self, label: str, *, enabled: bool = True, stream=None, interactive: bool | None = None,
                 width: int = 30, min_interval_s: float = 0.1):
        self.label = label
        self.enabled = bool(enabled)
        self._stream = stream
        self._interactive = interactive
        self.width = int(width)
        self.min_interval_s = float(min_interval_s)
        self.start = time.perf_counter()
        self.done = 0
        self.total = 0
        self.stage = None
        self._last_draw = -float("inf")
        self._drawn = False
        self._closed = False

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stderr

    @property
    def interactive(self) -> bool:
        if self._interactive is not None:
            return bool(self._interactive)
        isatty = getattr(self.stream, "isatty", None)
        try:
            return bool(isatty and isatty())
        except ValueError:  # closed stream
            return False

    def __call__(self, done, total, stage: str | None = None) -> None:
        self.done, self.total = int(done), int(total)
        self.stage = None if stage is None else str(stage)
        if not self.enabled or not self.interactive:
            return
        now = time.perf_counter()
        if now - self._last_draw < self.min_interval_s and self.done < self.total:
            return
        self._last_draw = now
        self.stream.write("\r" + self.render(now))
        self.stream.flush()
        self._drawn = True

    def render(self, now: float | None = None) -> str:
        """The bar text for the current state (no line ending)."""
        now = time.perf_counter() if now is None else now
        elapsed = now - self.start
        frac = min(1.0, self.done / self.total) if self.total > 0 else 0.0
        filled = int(round(frac * self.width))
        text = f"{self.label} [{'#' * filled}{'.' * (self.width - filled)}] {100 * frac:3.0f}%  {self._count()}  {elapsed:.1f} s"
        if 0 < frac < 1:
            text += f", ~{elapsed * (1 - frac) / frac:.0f} s left"
        return text

    def _count(self) -> str:
        return self.stage if self.stage is not None else f"{self.done}/{self.total}"

    def close(self) -> None:
        """Finish: end the terminal line, or write the one summary line when not on a terminal."""
        if self._closed:
            return
        self._closed = True
        if not self.enabled or self.total == 0:
            return
        elapsed = time.perf_counter() - self.start
        if self.interactive:
            if self._drawn:
                self.stream.write("\r" + self.render() + "\n")
        else:
            self.stream.write(f"{self.label}: {self._count()} in {elapsed:.1f} s\n")
        self.stream.flush()

    def __enter__(self) -> "ProgressBar":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self._drawn and self.enabled:
            # leave the terminal on a fresh line before the error message
            self.stream.write("\n")
            self.stream.flush()
            self._closed = True
