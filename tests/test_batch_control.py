"""The batch layer's control of its cluster: workers that die, a resent task, Ctrl-C, closing.

Cheap tasks of :mod:`bayes_rheo.batch.checks`, no fit: apart from ``test_batch.py`` so
that the two files, which both start clusters, run side by side under xdist.
"""

import time

from bayes_rheo.batch import Task, execute, run

CHECKS = "bayes_rheo.batch.checks"


def test_a_finished_task_is_not_recomputed_when_its_worker_dies_later(tmp_path, capfd):
    log = tmp_path / "a.log"
    work = [
        Task("a", f"{CHECKS}:note_run", {"log": str(log), "value": 1}),
        # the one worker finishes "a", then dies a second into "b"
        Task("b", f"{CHECKS}:die_once", {"marker": str(tmp_path / "killed"), "after": 1.0,
             "func": f"{CHECKS}:note_run", "kwargs": {"log": str(tmp_path / "b.log")}}),
    ]  # fmt: skip
    report = run(work, tmp_path / "out", workers=1)
    assert sorted(report.finished) == ["a", "b"]
    assert len(log.read_text().splitlines()) == 1  # "a" ran once
    assert report.records["a"]["result"] == 1
    err = capfd.readouterr().err
    assert "lose already computed" not in err and "recomputed" not in err, err


def test_a_task_sent_again_after_it_finished_is_not_run_again(tmp_path):
    log = tmp_path / "runs.log"
    task = Task("a", f"{CHECKS}:note_run", {"log": str(log)})
    assert execute(task, str(tmp_path)) == "done"
    first = (tmp_path / "a.json").read_text()
    assert execute(task, str(tmp_path)) == "done"  # as the scheduler may resend it
    assert len(log.read_text().splitlines()) == 1
    assert (tmp_path / "a.json").read_text() == first


INTERRUPTED_BATCH = """
import sys
from pathlib import Path
from bayes_rheo.batch import Task, run
from bayes_rheo.batch.core import Interrupted

if __name__ == "__main__":
    tmp = Path(sys.argv[1])
    quick = [Task(f"t{i}", "bayes_rheo.batch.checks:note_run", {"log": str(tmp / f"t{i}.log")})
             for i in range(2)]
    held = [Task(f"t{i}", "bayes_rheo.batch.checks:wait_for",
                 {"path": str(tmp / "go"), "log": str(tmp / f"t{i}.log")}) for i in range(2, 6)]
    try:
        report = run(quick + held, tmp / "out", workers=2, progress=lambda l: print(l, flush=True))
    except Interrupted as exc:
        print("INTERRUPTED", exc.report.line(), flush=True)
        sys.exit(130)
    print("DONE", report.line(), flush=True)
"""


def test_ctrl_c_stops_the_batch_cleanly_and_the_same_command_resumes(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    script = tmp_path / "batch.py"
    script.write_text(INTERRUPTED_BATCH)

    def start():
        return subprocess.Popen(
            [sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, start_new_session=True,
        )  # fmt: skip

    proc = start()
    seen = []
    # (the pipe is read to its end below, and closed with the process)
    for line in proc.stdout:  # both quick tasks done ...
        seen.append(line)
        if sum(ln.endswith(": done\n") for ln in seen) == 2:
            break
    end = time.monotonic() + 30  # ... and both workers held in a task
    while sum((tmp_path / f"t{i}.log").exists() for i in range(2, 6)) < 2:
        assert time.monotonic() < end, "".join(seen)
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches every process of the command
    rest, _ = proc.communicate(timeout=60)
    out = "".join(seen) + rest
    assert proc.returncode == 130, out
    assert "interrupted: stopping the workers" in out
    assert "INTERRUPTED 2 finished, 0 resumed (done before), 0 failed, 4 not run" in out, out
    for bad in ("Traceback", "CancelledError", "still alive", "WARNING"):
        assert bad not in out, out
    (tmp_path / "go").write_text("")
    again = start()
    out, _ = again.communicate(timeout=120)
    assert again.returncode == 0, out
    assert "DONE 4 finished, 2 resumed (done before), 0 failed" in out, out
    for i in range(2):
        assert len((tmp_path / f"t{i}.log").read_text().splitlines()) == 1


def test_a_normal_close_does_not_wait_on_workers_slow_to_shut_down(tmp_path):
    # a worker that has compiled a model takes seconds to tear its interpreter down, more
    # than the nanny waits (4 s: "still alive ..., killing"); forked workers skip it
    work = [
        Task(f"s{i}", f"{CHECKS}:slow_exit", {"seconds": 10.0, "marker": str(tmp_path / f"s{i}")})
        for i in range(2)
    ]
    start = time.perf_counter()
    report = run(work, tmp_path / "out", workers=2)
    took = time.perf_counter() - start
    assert sorted(report.finished) == ["s0", "s1"]
    assert not list(tmp_path.glob("s?")), "a worker ran its interpreter's shutdown"
    assert took < 10.0, took  # the close did not wait for the shutdown
