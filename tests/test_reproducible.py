"""A seeded fit gives the same draws whatever the compiled-code caches hold.

Two fresh processes fit the same small problem: the first with empty numba and
PyTensor caches (everything compiled afresh, as on a new machine), the second with
those caches filled by the first (everything loaded from disk); and this process,
whose caches are whatever the suite left, meanwhile. The draws must agree to the bit.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

from bayes_rheo.cli import BUNDLED_DATA

HERE = Path(__file__).parent


def fresh_process_fit(cache: Path) -> subprocess.Popen:
    env = {
        **os.environ,
        "NUMBA_CACHE_DIR": str(cache / "numba"),
        "PYTENSOR_FLAGS": f"base_compiledir={cache / 'pytensor'}",
    }
    return subprocess.Popen(
        [sys.executable, str(HERE / "seeded_fit.py"), str(BUNDLED_DATA)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def digest(proc: subprocess.Popen) -> dict:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return json.loads(out.splitlines()[-1])


def test_a_seeded_fit_is_the_same_with_cold_and_warm_caches(tmp_path):
    sys.path.insert(0, str(HERE))
    import seeded_fit

    cold = fresh_process_fit(tmp_path)
    here = seeded_fit.run(str(BUNDLED_DATA))  # on the other core while the cold one compiles
    cold = digest(cold)
    assert any((tmp_path / "numba").rglob("*.nbi")), "the cold run filled no numba cache"
    assert any((tmp_path / "pytensor").rglob("*.nbi")), "the cold run filled no PyTensor cache"
    warm = digest(fresh_process_fit(tmp_path))
    assert cold == warm, "a fresh compile and a cached load gave other draws"
    assert here == cold, "this process gave other draws than a fresh one"
