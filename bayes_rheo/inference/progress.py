"""What a fit is doing, on stderr: one line per phase with elapsed seconds.

Lines are written whether or not stderr is a terminal (a fit run from a script or a
notebook says what it is doing too). Sampling progress is nutpie's progress bar on a
terminal; elsewhere, a line every ``interval`` seconds from nutpie's progress
callback.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO


class Phases:
    """Report the phases of a run.

    Parameters
    ----------
    verbosity : {"quiet", "phases", "progress"}
        ``quiet``: nothing; ``phases``: one line per phase and the total;
        ``progress``: also the sampler's progress.
    stream : file, optional
        Where to write (default ``sys.stderr``).
    interval : float
        Seconds between sampling-progress lines when ``stream`` is not a terminal.
    """

    def __init__(self, verbosity: str = "progress", stream: TextIO | None = None, interval=10.0):
        if verbosity not in ("quiet", "phases", "progress"):
            raise ValueError(f"verbosity: expected quiet, phases or progress, got {verbosity!r}")
        self.verbosity = verbosity
        self.stream = stream if stream is not None else sys.stderr
        self.interval = float(interval)
        self.start = time.perf_counter()
        self._lock = threading.Lock()
        self._last = 0.0

    def elapsed(self) -> float:
        """Seconds since this reporter was made."""
        return time.perf_counter() - self.start

    def say(self, text: str) -> None:
        """Write one line, stamped with the elapsed time."""
        if self.verbosity == "quiet":
            return
        with self._lock:
            print(f"bayes-rheo [{self.elapsed():6.1f} s] {text}", file=self.stream, flush=True)

    def done(self, what: str = "done") -> None:
        """Write the closing line with the total time."""
        self.say(f"{what} in {self.elapsed():.1f} s")

    @property
    def bar(self) -> bool:
        """Whether nutpie should draw its own progress bar (a terminal, progress on)."""
        return self.verbosity == "progress" and _is_terminal(self.stream)

    def sampler_callback(self, lines: bool = False):
        """Return a nutpie ``progress_callback`` writing a line every ``interval`` s, or None.

        None where nutpie draws its own bar (a terminal) unless ``lines``: a run that
        needs the callback for itself has no bar, and writes lines instead.
        """
        if self.verbosity != "progress" or (self.bar and not lines):
            return None

        def callback(chains) -> None:
            now = time.perf_counter()
            if now - self._last < self.interval:
                return
            self._last = now
            done = sum(c.finished_draws for c in chains)
            total = sum(c.total_draws for c in chains)
            tuning = sum(1 for c in chains if c.tuning)
            divergences = sum(c.divergences for c in chains)
            steps = sum(c.total_num_steps for c in chains)
            per_draw = steps / done if done else float("nan")
            self.say(
                f"  sampling: {done}/{total} draws ({tuning} chain(s) tuning), "
                f"{per_draw:.0f} leapfrog steps per draw, {divergences} divergences"
            )

        return callback


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
