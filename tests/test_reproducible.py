"""A seeded fit gives the same draws whatever the compiled-code caches hold.

Two fresh processes fit the same small problem: the first with empty numba and
PyTensor caches (everything compiled afresh, as on a new machine), the second with
those caches filled by the first (everything loaded from disk); and this process,
whose caches are whatever the suite left. The draws must agree to the bit. The two
processes start when the session does (``conftest.py``), on the core the rest of the
suite leaves idle.
"""

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from bayes_rheo.io.resources import BUNDLED_DATA

HERE = Path(__file__).parent


def test_a_seeded_fit_is_the_same_with_cold_and_warm_caches(fresh_process_fits):
    sys.path.insert(0, str(HERE))
    import seeded_fit

    here = seeded_fit.run(str(BUNDLED_DATA))
    cache, cold, warm = fresh_process_fits()
    assert any((cache / "numba").rglob("*.nbi")), "the cold run filled no numba cache"
    assert any((cache / "pytensor").rglob("*.nbi")), "the cold run filled no PyTensor cache"
    assert cold == warm, "a fresh compile and a cached load gave other draws"
    assert here == cold, "this process gave other draws than a fresh one"


def test_openblas_kernels_are_pinned_where_numpy_comes_after_bayes_rheo():
    # OpenBLAS's kernels differ by CPU, and with them the mode and the chains' starts:
    # bayes_rheo pins the AVX2 set on every x86-64 machine that has it
    pytest.importorskip("threadpoolctl")
    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("x86-64 only")
    with open("/proc/cpuinfo") as f:
        if "avx2" not in f.read().split():
            pytest.skip("no AVX2")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    code = (
        "import bayes_rheo, numpy\n"
        "from threadpoolctl import threadpool_info\n"
        "print(sorted({i.get('architecture') for i in threadpool_info()"
        " if i['internal_api'] == 'openblas'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['Haswell']"


def test_numpy_before_bayes_rheo_is_said_where_the_pin_cannot_act():
    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("x86-64 only")
    with open("/proc/cpuinfo") as f:
        flags = next((line for line in f if line.startswith("flags")), "").split()
    if "avx512f" not in flags or "avx2" not in flags:
        pytest.skip("no AVX-512: OpenBLAS picks the pinned kernels itself")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    out = subprocess.run(
        [sys.executable, "-W", "always", "-c", "import numpy\nimport bayes_rheo"],
        env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "numpy was imported before bayes_rheo" in out.stderr
    quiet = subprocess.run(
        [sys.executable, "-W", "always", "-c", "import bayes_rheo\nimport numpy"],
        env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr
