"""Fixtures shared by the test modules.

The suite's one sampled fit of the bundled data (:func:`small_fit`) is made once per
session by ``bayes-rheo fit`` in a fresh process with empty compile caches, as on a new
machine, and read by every test that only reads a result: the command line, the
summaries, the derived fields, the post-processing checks and the tour notebook.
``test_reproducible.py`` compares it with the same command run again with the caches it
filled (also made in the background, :func:`warm_rerun`). Under
pytest-xdist the workers share it (a file lock); with pytest's cache on, it is kept
between runs, keyed by everything it depends on (the package's source, the specs, the
data, the locked versions and the command), so an edit of any of them makes it anew.
"""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from filelock import FileLock

from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA

HERE = Path(__file__).parent
ROOT = HERE.parent

#: The shared fit: two particle types of two materials, one with wall torques (the
#: circles), one with photoelastic profiles and no torque (Vi4); one short chain.
SMALL_FIT_DATA = ("acrylic-circle-10kPa", "vi4-0.58kPa")
SMALL_FIT_SETTINGS = ("--draws", "30", "--tune", "30", "--chains", "1", "--seed", "5")


@pytest.fixture(scope="session")
def bundled():
    """The eight bundled datasets."""
    return load_datasets([BUNDLED_DATA])


@dataclass(frozen=True)
class SmallFit:
    """The shared fit's result file, what the command wrote on stderr, and its caches."""

    path: Path
    stderr: str
    caches: Path

    def command(self, out: Path) -> list[str]:
        """The ``bayes-rheo fit`` command that made it, writing to ``out``."""
        data = [str(BUNDLED_DATA / name) for name in SMALL_FIT_DATA]
        return ["fit", *data, *SMALL_FIT_SETTINGS, "--out", str(out), "--no-progress"]

    def run_fresh(self, out: Path) -> subprocess.CompletedProcess:
        """Run the command in a fresh process on this fit's compile caches."""
        env = {
            **os.environ,
            "NUMBA_CACHE_DIR": str(self.caches / "numba"),
            "PYTENSOR_FLAGS": f"base_compiledir={self.caches / 'pytensor'}",
        }
        code = "import sys; from bayes_rheo.cli import main; sys.exit(main(sys.argv[1:]))"
        return subprocess.run(
            [sys.executable, "-c", code, *self.command(out)],
            env=env, capture_output=True, text=True, timeout=1200,
        )  # fmt: skip


def digest(path) -> dict:
    """Hashes of every stored posterior and prior variable, and the mode's log density."""
    from bayes_rheo.io.results import load

    dt = load(path)
    out = {}
    for group in ("posterior", "prior"):
        for name in sorted(dt[group].data_vars):
            values = np.ascontiguousarray(dt[group][name].values)
            out[f"{group}/{name}"] = hashlib.sha256(values.tobytes()).hexdigest()
    out["start_logp"] = float(dt["sample_stats"].attrs["start_logp"]).hex()
    return out


def _inputs_hash() -> str:
    """Hash of everything the shared fit depends on."""
    digest = hashlib.sha256(json.dumps([SMALL_FIT_DATA, SMALL_FIT_SETTINGS]).encode())
    files = [
        *sorted((ROOT / "bayes_rheo").rglob("*.py")),
        *sorted((ROOT / "models").glob("*.toml")),
        *(BUNDLED_DATA / name / part for name in SMALL_FIT_DATA for part in ("meta.toml",
          "profiles.csv")),
        ROOT / "uv.lock",
    ]  # fmt: skip
    for path in files:
        digest.update(f"{path.relative_to(ROOT)}\0".encode() + path.read_bytes())
    digest.update(sys.executable.encode())
    return digest.hexdigest()[:16]


def _shared_folder(config, tmp_path_factory, shared: bool = False) -> Path:
    """pytest's cache (kept between runs) if on, else the run's temporary folder.

    Under xdist the run's temporary folder is the parent of each worker's (``shared``:
    the controller's own, which is that parent).
    """
    cache = getattr(config, "cache", None)
    if cache is not None:
        return Path(cache.mkdir("bayes_rheo_small_fit"))
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") and not shared else base


def _make_small_fit(root: Path) -> SmallFit:
    """Return the shared fit under ``root``, fitting it first if no one has (locked)."""
    key = _inputs_hash()
    folder = root / key
    fit = SmallFit(folder / "new" / "fit.nc", "", folder / "caches")
    with FileLock(str(root / "fit.lock")):
        done = folder / "done.json"
        if not done.exists():
            for old in root.iterdir():  # an earlier source's fit: not needed again
                if old.is_dir():
                    shutil.rmtree(old, ignore_errors=True)
            out = fit.run_fresh(fit.path)
            if out.returncode:
                raise RuntimeError(f"the shared fit failed:\n{out.stderr}")
            done.write_text(json.dumps({"stderr": out.stderr}))
        stderr = json.loads(done.read_text())["stderr"]
    return SmallFit(fit.path, stderr, fit.caches)


def warm_rerun(fit: SmallFit) -> tuple[Path, str, bool]:
    """The shared fit's command again in a fresh process, its caches filled (locked, once).

    Returns the result file, the process's stderr and whether it failed.
    """
    out = fit.path.parent.parent / "warm" / "fit.nc"
    with FileLock(str(fit.path.parent.parent / "warm.lock")):
        record = out.parent / "done.json"
        if not record.exists():
            run = fit.run_fresh(out)
            record.write_text(json.dumps({"stderr": run.stderr, "failed": run.returncode != 0}))
        done = json.loads(record.read_text())
        return out, done["stderr"], done["failed"]


def _wants_small_fit(config) -> bool:
    """Whether the test files this session was given use the shared fit."""
    paths = [Path(a.split("::")[0]) for a in config.args] or [HERE]
    files = [f for p in paths for f in ([p] if p.is_file() else sorted(p.rglob("test_*.py")))]
    return any("small_fit" in f.read_text() for f in files if f.suffix == ".py")


class _Prefetch(threading.Thread):
    """The shared fit, made while the first tests run (on the core they leave idle)."""

    def __init__(self, root: Path):
        super().__init__(daemon=True)
        self.root = root

    def run(self):
        try:  # the fit, then its warm rerun (test_reproducible.py)
            warm_rerun(_make_small_fit(self.root))
        except Exception:  # the fixture and the test try again and report it
            pass


@pytest.hookimpl(trylast=True)  # after pytest has set up its temporary folders
def pytest_configure(config):
    """Under xdist, the controller starts the shared fit before the workers start."""
    if os.environ.get("PYTEST_XDIST_WORKER") or not getattr(config.option, "numprocesses", 0):
        return
    if _wants_small_fit(config):
        _Prefetch(_shared_folder(config, config._tmp_path_factory, shared=True)).start()


#: The files that read the shared fit go last (it is made while the others run, so no
#: worker waits on it), the longest of them first.
LAST = ("test_reproducible.py", "test_notebook.py", "test_fit.py", "test_cli.py")


def _file_rank(item) -> int:
    name = item.path.name
    return 1 + LAST.index(name) if name in LAST else 0


@pytest.hookimpl(trylast=True)  # after -m and -k have deselected
def pytest_collection_modifyitems(session, config, items):
    """Order the files (a stable sort, the same on every worker); without xdist, start
    the shared fit as soon as the tests that use it are known."""
    items.sort(key=_file_rank)
    if os.environ.get("PYTEST_XDIST_WORKER") or getattr(config.option, "numprocesses", 0):
        return
    if any("small_fit" in getattr(item, "fixturenames", ()) for item in items):
        _Prefetch(_shared_folder(config, config._tmp_path_factory)).start()


@pytest.fixture(scope="session")
def small_fit(request, tmp_path_factory) -> SmallFit:
    """The shared fit (made here, or by the prefetch, another worker or an earlier run)."""
    return _make_small_fit(_shared_folder(request.config, tmp_path_factory))
