"""A seeded fit gives the same draws whatever the compiled-code caches hold.

The suite's shared fit (``conftest.py``) is ``bayes-rheo fit`` in a fresh process with
empty numba and PyTensor caches (everything compiled afresh, as on a new machine). The
same command runs again in a fresh process with those caches filled (everything loaded
from disk; started in the background as soon as the first is done). The README's Python
example fits the same data with the same settings through ``br.fit``, as a script in a
fresh process on those filled caches (``test_readme.py``). The draws must agree to the
bit.
"""

import os
import platform
import subprocess
import sys

import pytest
from conftest import digest, warm_rerun


def test_a_seeded_fit_is_the_same_with_cold_and_warm_caches(small_fit):
    assert any((small_fit.caches / "numba").rglob("*.nbi")), "no numba cache was filled"
    assert any((small_fit.caches / "pytensor").rglob("*.nbi")), "no PyTensor cache was filled"
    warm, stderr, failed = warm_rerun(small_fit)
    assert not failed, stderr
    # the log density's wrappers are compiled in the cold process and loaded in the warm
    assert "compiled and cached in" in small_fit.stderr, small_fit.stderr
    assert "loaded from the compile cache in" in stderr, stderr
    cold = digest(small_fit.path)
    assert digest(warm) == cold, "a fresh compile and a cached load differ"
    # the same fit through the Python API, as a script: tests/test_readme.py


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
