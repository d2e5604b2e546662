"""A seeded fit gives the same draws whatever the compiled-code caches hold.

Two fresh processes fit the same small problem: the first with empty numba and
PyTensor caches (everything compiled afresh, as on a new machine), the second with
those caches filled by the first (everything loaded from disk); and this process,
whose caches are whatever the suite left. The draws must agree to the bit. The two
processes start when the session does (``conftest.py``), on the core the rest of the
suite leaves idle.
"""

import sys
from pathlib import Path

from bayes_rheo.cli import BUNDLED_DATA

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
