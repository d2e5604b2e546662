"""Tasks that exercise a cluster: a worker that dies mid-task, a task that fails, no work.

``bayes_rheo.batch.checks:die_once`` kills its worker process the first time it runs
(a marker file says it has), then runs the task it wraps: the scheduler must rerun it on
another worker. ``note_run`` counts how often a task ran, ``wait_for`` holds a worker
until a file appears (a batch to interrupt), ``slow_exit`` makes a worker slow to shut
down. Used by the tests; a lab can run them to check its own cluster's setup.
"""

from __future__ import annotations

import atexit
import os
import time
from pathlib import Path

from bayes_rheo.batch.core import resolve


def die_once(marker: str, func: str, kwargs: dict, after: float = 0.0):
    """Kill this worker process the first time (``marker`` absent), else run ``func``.

    ``after`` [s]: how long the task runs before its worker dies.
    """
    path = Path(marker)
    if not path.exists():
        path.write_text(str(os.getpid()))
        time.sleep(after)
        os._exit(1)  # the worker dies as a killed process would: no cleanup, no result
    return resolve(func)(**kwargs)


def fail(message: str):
    """Raise, as a fit that breaks would."""
    raise RuntimeError(message)


def echo(**kwargs):
    """Return the settings and do nothing: the batch layer's own cost per task."""
    return kwargs


def note_run(log: str, value: int = 0, seconds: float = 0.0):
    """Append this process's id to ``log`` (a line each time the task runs), then sleep.

    ``seconds`` [s]: how long the task takes. Returns ``value``.
    """
    with open(log, "a") as f:
        f.write(f"{os.getpid()}\n")
    time.sleep(seconds)
    return value


def wait_for(path: str, log: str, timeout: float = 60.0):
    """Note the run in ``log``, then wait until ``path`` exists (or ``timeout`` [s] passes)."""
    note_run(log)
    end = time.monotonic() + timeout
    while not Path(path).exists() and time.monotonic() < end:
        time.sleep(0.05)
    return Path(path).exists()


def slow_exit(seconds: float, marker: str):
    """Make this worker's interpreter take ``seconds`` [s] to shut down, as after a compile.

    The shutdown writes ``marker`` first: a worker that ends without the interpreter's
    shutdown (as a forked one does) leaves none.
    """

    def shut_down():
        Path(marker).write_text(str(os.getpid()))
        time.sleep(seconds)

    atexit.register(shut_down)
    return seconds
