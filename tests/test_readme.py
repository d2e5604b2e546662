"""Every Python block of the README runs as written, from the checkout's top folder."""

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_the_readme_has_python_examples():
    assert BLOCKS


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_a_readme_example_runs(code, monkeypatch):
    monkeypatch.chdir(ROOT)
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    if "speed_profile" in code:  # the library example: the truth's v against the data
        ds, v = namespace["ds"], namespace["v"]
        z = (np.log(ds.v) - np.log(v)) / (ds.v_se / ds.v)
        assert v.shape == ds.r.shape and np.median(np.abs(z)) < 2
