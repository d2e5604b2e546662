"""Many independent tasks on Dask distributed: one result file per task, resumable.

A task is a named call ``func(**kwargs)`` (``func`` a module-level function, so that
workers can import it). :func:`run` sends the tasks to a Dask cluster -- a local
cluster of single-threaded worker processes by default, or an existing one by its
scheduler address -- and each task's worker writes the result as soon as it finishes:
``DIR/<key>.json`` (atomically), holding the task's settings, its result or its error,
and the time it took. Nothing is done twice: a rerun of the same tasks skips every key
whose file says ``done``, and reruns failed ones; a finished task's result lives in its
file only, so a worker that dies later costs no finished work. A worker that dies
mid-task has its task rerun on another worker by the scheduler (up to ``retries``
times); a task that raises records the error and does not stop the others. Ctrl-C
stops the batch with :class:`Interrupted`, saying what is done; the same call resumes.

"The same tasks" means the same :attr:`Task.identity`: what the result depends on, by
content (the data's and the spec's hashes, the settings), not by the paths that name
them, so a folder of results is never resumed on data or a spec edited in place.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import signal
import socket
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from bayes_rheo.errors import OptionError
from bayes_rheo.io._atomic import atomic_path

DONE, FAILED = "done", "failed"


@dataclass(frozen=True)
class Task:
    """One call: ``func`` (``"module:function"``) with ``kwargs``, its result at ``key``.

    ``identity`` is what the result depends on, compared when a finished result is
    resumed; by default ``func`` and ``kwargs``. A task whose kwargs name files (data,
    a spec) gives their content hashes there instead of their paths.
    """

    key: str
    func: str
    kwargs: dict = field(default_factory=dict)
    identity: dict | None = None

    def fingerprint(self) -> dict:
        """Return the identity as a record stores it (JSON types)."""
        ident = {"func": self.func, **self.kwargs} if self.identity is None else self.identity
        return json.loads(json.dumps(ident))


class Interrupted(KeyboardInterrupt):
    """A batch stopped by Ctrl-C (or SIGINT); ``report`` says what is done."""

    def __init__(self, report: BatchReport):
        super().__init__(report.line())
        self.report = report


@dataclass
class BatchReport:
    """What a batch did: tasks finished now, resumed (already done), failed; their records."""

    finished: list[str]
    resumed: list[str]
    failed: list[str]
    records: dict[str, dict]
    seconds: float
    not_run: list[str] = field(default_factory=list)

    def line(self) -> str:
        """One line for the CLI."""
        line = (
            f"{len(self.finished)} finished, {len(self.resumed)} resumed (done before), "
            f"{len(self.failed)} failed"
        )
        if self.not_run:
            line += f", {len(self.not_run)} not run"
        return f"{line}, in {self.seconds:.0f} s"


def resolve(func: str) -> Callable:
    """Import ``"package.module:function"``."""
    module, _, name = func.partition(":")
    return getattr(importlib.import_module(module), name)


def result_path(out: Path, key: str) -> Path:
    """Return the result file of a task."""
    return Path(out) / f"{key}.json"


def read_record(out: Path, key: str) -> dict | None:
    """Return a task's record, or None if it has none (or an unreadable one: it is rerun)."""
    path = result_path(out, key)
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _check_same_task(out: Path, task: Task, record: dict) -> None:
    """Refuse to resume a result made by another call, other settings or other content."""
    asked = task.fingerprint()
    made = record.get("identity", {"func": record.get("func"), **record.get("kwargs", {})})
    differ = sorted(k for k in asked.keys() | made.keys() if asked.get(k) != made.get(k))
    if differ:
        what = ", ".join(f"{k} = {made.get(k)!r} there, {asked.get(k)!r} now" for k in differ)
        raise OptionError(
            f"{result_path(out, task.key)}: a finished result of other settings or other "
            f"data ({what}); expected the same command on the same files to resume it: use "
            "another output folder, or remove that one"
        )


def _finished(out: Path, task: Task) -> bool:
    """Whether ``task`` has a ``done`` record under ``out`` (of the same identity)."""
    record = read_record(out, task.key)
    if record and record.get("status") == DONE:
        _check_same_task(out, task, record)
        return True
    return False


def execute(task: Task, out: str) -> str:
    """Run one task and write its record atomically; return its status (worker side).

    A task already ``done`` under ``out`` is not run again (the scheduler may resend a
    task whose worker died after it had finished).
    """
    if _finished(Path(out), task):
        return DONE
    t = time.perf_counter()
    record = {
        "key": task.key,
        "func": task.func,
        "kwargs": task.kwargs,
        "identity": task.fingerprint(),
    }
    try:
        record["result"] = resolve(task.func)(**task.kwargs)
        record["status"] = DONE
    except Exception as exc:  # recorded, and the other tasks go on
        record["status"] = FAILED
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = traceback.format_exc()
    record["seconds"] = time.perf_counter() - t
    record["host"] = f"{socket.gethostname()}:{os.getpid()}"
    with atomic_path(result_path(Path(out), task.key), suffix=".json") as tmp:
        tmp.write_text(json.dumps(record, indent=1))
    return record["status"]


#: Worker processes are forked from a fork server: a worker that has compiled a model
#: takes seconds to tear its interpreter down, longer than the nanny waits on close
#: (4 s: "Worker process still alive ..., killing"); a forked process ends at once.
WORKER_PROCESSES = {"distributed.worker.multiprocessing-method": "forkserver"}


def local_cluster(workers: int | None = None):
    """Start a local Dask cluster of single-threaded worker processes (default: one per core)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set(WORKER_PROCESSES):
        return LocalCluster(
            n_workers=workers or os.cpu_count() or 1,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            # the scheduler's HTTP routes on a free port, not 8787: two batches on one
            # machine (or a test beside a running batch) must not collide
            scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"},
            preload=["bayes_rheo.batch.worker"],  # Ctrl-C is the batch's to handle
        )


def run(
    tasks: Iterable[Task],
    out: Path | str,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    retries: int = 2,
    serial: bool = False,
    progress: Callable[[str], None] | None = None,
) -> BatchReport:
    """Run tasks that have no ``done`` record under ``out``; return what happened.

    Parameters
    ----------
    tasks : iterable of Task
        Keys must be unique.
    out : path
        Folder of the result files (created).
    workers : int, optional
        Worker processes of the local cluster (default: the core count); each is
        single-threaded. Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``), e.g. started by
        dask-jobqueue on a SLURM or PBS cluster.
    retries : int
        Times a task is resubmitted after its worker died.
    serial : bool
        Run in this process, one task after another (the reference for tests).
    progress : callable, optional
        Called with a line per finished task.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = list(tasks)
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    start = time.perf_counter()
    resumed = [t.key for t in tasks if _finished(out, t)]
    todo = [t for t in tasks if t.key not in resumed]
    say = progress or (lambda line: None)
    try:
        if todo and serial:
            for task in todo:
                say(f"{task.key}: {execute(task, str(out))}")
        elif todo:
            _run_on_cluster(todo, out, workers, scheduler, retries, say)
    except KeyboardInterrupt:
        raise Interrupted(_report(out, keys, todo, resumed, start, interrupted=True)) from None
    return _report(out, keys, todo, resumed, start)


def _run_on_cluster(todo, out, workers, scheduler, retries, say) -> None:
    """Submit the tasks; drop each future as it completes (its result is in its file)."""
    import dask
    from distributed import Client, wait

    with dask.config.set(WORKER_PROCESSES):  # a worker restarted after a death too
        cluster = None if scheduler else local_cluster(workers)
        client = Client(scheduler or cluster)
        try:
            # no future is kept once done: a finished task the client still held would be
            # recomputed when its worker dies
            pending = {
                client.submit(execute, task, str(out), key=task.key, pure=False, retries=retries)
                for task in todo
            }
            with _ctrl_c_noted() as stop:
                while pending:
                    if stop.is_set():
                        raise KeyboardInterrupt
                    try:
                        done, pending = wait(pending, timeout=0.5, return_when="FIRST_COMPLETED")
                    except TimeoutError:
                        continue
                    for future in done:
                        try:
                            status = future.result()
                        except Exception as exc:  # the worker died more often than retries allow
                            status = f"lost ({type(exc).__name__}: {exc})"
                        say(f"{future.key}: {status}")
                        future.release()
        except KeyboardInterrupt:
            say("interrupted: stopping the workers (finished results are kept)")
            raise
        finally:
            _close(client, cluster)


@contextlib.contextmanager
def _ctrl_c_noted():
    """Note Ctrl-C in an event the waiting loop checks, instead of raising where it lands.

    A KeyboardInterrupt raised inside a finaliser or a callback of the client is printed
    and dropped ("Exception ignored in ..."), and the batch would wait on its workers for
    ever; the loop raises it itself at its next look (every 0.5 s). Outside the main
    thread signals cannot be caught, and nothing changes.
    """
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


def _close(client, cluster) -> None:
    """Close the client, and a local cluster with its workers; log nothing while closing.

    On Ctrl-C the workers are still fitting: what they hold is lost either way (a
    finished task is in its file), and a busy worker is killed after the nanny's wait
    (4 s); the warnings about its cancelled task and the kill are not shown.
    """
    quiet = [logging.getLogger(name) for name in ("distributed", "tornado", "asyncio")]
    levels = [log.level for log in quiet]
    for log in quiet:
        log.setLevel(logging.CRITICAL)
    try:
        with contextlib.suppress(Exception):
            if cluster is not None:
                client.shutdown()  # the scheduler and the workers with it
            else:
                client.close()  # an existing cluster is not ours to stop
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()
    finally:
        for log, level in zip(quiet, levels, strict=True):
            log.setLevel(level)


def _report(out, keys, todo, resumed, start, *, interrupted: bool = False) -> BatchReport:
    """Read what the result files say; a task without one was lost, or not run if stopped."""
    found = {k: read_record(out, k) for k in keys}
    not_run = [k for k in keys if found[k] is None] if interrupted else []
    records = {k: r or {"status": "lost"} for k, r in found.items()}
    finished = [t.key for t in todo if records[t.key].get("status") == DONE]
    failed = [k for k in keys if records[k].get("status") != DONE and k not in not_run]
    return BatchReport(
        finished, resumed, failed, records, time.perf_counter() - start, not_run=not_run
    )
