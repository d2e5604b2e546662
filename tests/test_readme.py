"""Every Python block of the README runs as written, in a folder beside the data.

The library example fits the suite's shared fit's data with its settings through
``br.fit`` in this process: its draws must be the command line's to the bit, whatever
this process's compile caches hold (the shared fit compiled everything afresh).
"""

import re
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
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    if "speed_profile" in code:  # the forward model: the truth's v against the data
        ds, v = namespace["ds"], namespace["v"]
        z = (np.log(ds.v) - np.log(v)) / (ds.v_se / ds.v)
        assert v.shape == ds.r.shape and np.median(np.abs(z)) < 2
    if "br.fit(" in code:
        small_fit = request.getfixturevalue("small_fit")
        assert digest(tmp_path / "results" / "first-look.nc") == digest(small_fit.path), (
            "br.fit gave other draws than `bayes-rheo fit` with the same data, seed and "
            "settings (tests/conftest.py: SMALL_FIT_DATA, SMALL_FIT_SETTINGS)"
        )
        summary, report = namespace["result"].summary(), namespace["report"]
        assert list(summary.index.names) == ["parameter", "particle"]
        assert {"mu_s", "A", "b"} == set(summary.index.get_level_values("parameter"))
        assert not report.converged and set(report.verdict.values()) == {"withheld"}
