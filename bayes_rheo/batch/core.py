"""Many independent tasks on Dask distributed: one result file per task, resumable.

A task is a named call ``func(**kwargs)`` (``func`` a module-level function, so that
workers can import it). :func:`run` sends the tasks to a Dask cluster -- a local
cluster of single-threaded worker processes by default, or an existing one by its
scheduler address -- and each task's worker writes the result as soon as it finishes:
``DIR/<key>.json`` (atomically), holding the task's settings, its result or its error,
and the time it took. Nothing is done twice: a rerun of the same tasks skips every key
whose file says ``done``, and reruns failed ones. A worker that dies mid-task has its
task rerun on another worker by the scheduler (up to ``retries`` times); a task that
raises records the error and does not stop the others.
"""

from __future__ import annotations

import importlib
import json
import os
import socket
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
    """One call: ``func`` (``"module:function"``) with ``kwargs``, its result at ``key``."""

    key: str
    func: str
    kwargs: dict = field(default_factory=dict)


@dataclass
class BatchReport:
    """What a batch did: tasks finished now, resumed (already done), failed; their records."""

    finished: list[str]
    resumed: list[str]
    failed: list[str]
    records: dict[str, dict]
    seconds: float

    def line(self) -> str:
        """One line for the CLI."""
        return (
            f"{len(self.finished)} finished, {len(self.resumed)} resumed (done before), "
            f"{len(self.failed)} failed, in {self.seconds:.0f} s"
        )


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
    """Refuse to resume a result made by another call or with other settings."""
    asked = json.loads(json.dumps(task.kwargs))  # as the record stores them
    made = record.get("kwargs", {})
    differ = sorted(k for k in asked.keys() | made.keys() if asked.get(k) != made.get(k))
    if record.get("func") != task.func or differ:
        what = ", ".join(f"{k} = {made.get(k)!r} there, {asked.get(k)!r} now" for k in differ)
        raise OptionError(
            f"{result_path(out, task.key)}: a finished result of other settings "
            f"({what or f'func {record.get("func")!r}, now {task.func!r}'}); expected the same "
            "command to resume it: use another output folder, or remove that one"
        )


def execute(task: Task, out: str) -> str:
    """Run one task and write its record atomically; return its status (worker side)."""
    t = time.perf_counter()
    record = {"key": task.key, "func": task.func, "kwargs": task.kwargs}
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


def local_cluster(workers: int | None = None):
    """Start a local Dask cluster of single-threaded worker processes (default: one per core)."""
    from distributed import LocalCluster

    return LocalCluster(
        n_workers=workers or os.cpu_count() or 1,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        # the scheduler's HTTP routes on a free port, not 8787: two batches on one
        # machine (or a test beside a running batch) must not collide
        scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"},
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
    resumed, todo = [], []
    for task in tasks:
        record = read_record(out, task.key)
        if record and record.get("status") == DONE:
            _check_same_task(out, task, record)
            resumed.append(task)
        else:
            todo.append(task)
    resumed = [t.key for t in resumed]
    say = progress or (lambda line: None)
    if todo and serial:
        for task in todo:
            say(f"{task.key}: {execute(task, str(out))}")
    elif todo:
        from distributed import Client, as_completed

        cluster = None if scheduler else local_cluster(workers)
        client = Client(scheduler or cluster)
        try:
            futures = [
                client.submit(execute, task, str(out), key=task.key, pure=False, retries=retries)
                for task in todo
            ]
            for future in as_completed(futures):
                try:
                    status = future.result()
                except Exception as exc:  # the worker died more often than retries allow
                    status = f"lost ({type(exc).__name__}: {exc})"
                say(f"{future.key}: {status}")
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    records = {k: read_record(out, k) or {"status": "lost"} for k in keys}
    finished = [t.key for t in todo if records[t.key].get("status") == DONE]
    failed = [k for k in keys if records[k].get("status") != DONE]
    return BatchReport(finished, resumed, failed, records, time.perf_counter() - start)
