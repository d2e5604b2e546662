"""Tasks that exercise a cluster: a worker that dies mid-task, a task that fails, no work.

``bayes_rheo.batch.checks:die_once`` kills its worker process the first time it runs
(a marker file says it has), then runs the task it wraps: the scheduler must rerun it on
another worker. Used by the tests; a lab can run it to check its own cluster's setup.
"""

from __future__ import annotations

import os
from pathlib import Path

from bayes_rheo.batch.core import resolve


def die_once(marker: str, func: str, kwargs: dict):
    """Kill this worker process the first time (``marker`` absent), else run ``func``."""
    path = Path(marker)
    if not path.exists():
        path.write_text(str(os.getpid()))
        os._exit(1)  # the worker dies as a killed process would: no cleanup, no result
    return resolve(func)(**kwargs)


def fail(message: str):
    """Raise, as a fit that breaks would."""
    raise RuntimeError(message)


def echo(**kwargs):
    """Return the settings and do nothing: the batch layer's own cost per task."""
    return kwargs
