"""Fixtures shared by the test modules."""

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import pytest

from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA

HERE = Path(__file__).parent


@pytest.fixture(scope="session")
def bundled():
    """The eight bundled datasets."""
    return load_datasets([BUNDLED_DATA])


class _FreshProcessFits(threading.Thread):
    """``tests/seeded_fit.py`` in a fresh process with empty caches, then again warm."""

    def __init__(self):
        super().__init__(daemon=True)
        self.cache = Path(tempfile.mkdtemp(prefix="bayes-rheo-caches-"))
        self.results, self.error = [], None

    def run(self):
        env = {
            **os.environ,
            "NUMBA_CACHE_DIR": str(self.cache / "numba"),
            "PYTENSOR_FLAGS": f"base_compiledir={self.cache / 'pytensor'}",
        }
        try:
            for _ in ("cold", "warm"):
                out = subprocess.run(
                    [sys.executable, str(HERE / "seeded_fit.py"), str(BUNDLED_DATA)],
                    env=env, capture_output=True, text=True, timeout=900,
                )  # fmt: skip
                if out.returncode:
                    raise RuntimeError(out.stderr)
                self.results.append(json.loads(out.stdout.splitlines()[-1]))
        except Exception as exc:  # reported by the test that asks
            self.error = exc


_FITS = pytest.StashKey[_FreshProcessFits]()


@pytest.hookimpl(trylast=True)  # after -m and -k have deselected
def pytest_collection_modifyitems(session, config, items):
    """Start the fresh-process fits when the session starts, if a test will use them."""
    if any("fresh_process_fits" in getattr(item, "fixturenames", ()) for item in items):
        fits = _FreshProcessFits()
        fits.start()
        config.stash[_FITS] = fits


def pytest_unconfigure(config):
    fits = config.stash.get(_FITS, None)
    if fits is not None:
        fits.join(timeout=900)
        shutil.rmtree(fits.cache, ignore_errors=True)


@pytest.fixture
def fresh_process_fits(request):
    """Wait for the cold and the warm fresh-process fits: ``() -> (cache, cold, warm)``."""

    def wait():
        fits = request.config.stash[_FITS]
        fits.join(timeout=900)
        if fits.error is not None:
            raise fits.error
        cold, warm = fits.results
        return fits.cache, cold, warm

    return wait
