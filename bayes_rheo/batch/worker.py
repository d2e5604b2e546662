"""Set-up of a local cluster's worker processes (a Dask preload module).

Ctrl-C in a terminal reaches every process of the command, workers included: the batch
that started the cluster handles it, stops the workers and says what is done. A worker
stopped mid-task logs a warning about the cancelled task; its result was never written,
and the same command runs it again, so the warning is left out.
"""

from __future__ import annotations

import logging
import signal
import threading


def dask_setup(worker) -> None:
    """Ignore SIGINT in this worker process; no warning for a task cancelled at close."""
    logging.getLogger("distributed.worker.state_machine").setLevel(logging.ERROR)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
