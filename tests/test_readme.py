"""Every Python block of the README runs as written, in a folder beside the data.

The library example (the one that calls ``br.fit``) runs as a script in a fresh process,
as a reader would run it, on a copy of the compile caches the suite's shared fit filled:
it fits the shared fit's data with its settings, so its draws must be the command
line's to the bit (the shared fit compiled everything afresh; this one loads it).
"""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import digest

ROOT = Path(__file__).resolve().parent.parent
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_the_readme_has_python_examples():
    assert BLOCKS


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_a_readme_example_runs(code, monkeypatch, tmp_path, request):
    (tmp_path / "data").symlink_to(ROOT / "data")
    (tmp_path / "models").symlink_to(ROOT / "models")
    monkeypatch.chdir(tmp_path)
    if "br.fit(" in code:
        small_fit = request.getfixturevalue("small_fit")
        caches = shutil.copytree(small_fit.caches, tmp_path / "caches")
        env = {
            **os.environ,
            "NUMBA_CACHE_DIR": str(caches / "numba"),
            "PYTENSOR_FLAGS": f"base_compiledir={caches / 'pytensor'}",
        }
        run = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
        )
        assert run.returncode == 0, run.stderr
        assert digest(tmp_path / "results" / "first-look.nc") == digest(small_fit.path), (
            "br.fit gave other draws than `bayes-rheo fit` with the same data, seed and "
            "settings (tests/conftest.py: SMALL_FIT_DATA, SMALL_FIT_SETTINGS)"
        )
        assert "r_hat" in run.stdout and "withheld" in run.stdout, run.stdout
        return
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    if "speed_profile" in code:  # the forward model: the truth's v against the data
        ds, v = namespace["ds"], namespace["v"]
        z = (np.log(ds.v) - np.log(v)) / (ds.v_se / ds.v)
        assert v.shape == ds.r.shape and np.median(np.abs(z)) < 2
