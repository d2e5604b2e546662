"""The log density's C wrappers kept in the compile cache, against nutpie's own."""

import ctypes

import numpy as np
import nutpie
import pymc as pm

from bayes_rheo.inference.native import compile_pymc_model
from bayes_rheo.inference.start import _native_logp


def _model():
    """Shared data of three ranks and two dtypes, a transform, and a deterministic."""
    with pm.Model(coords={"obs": range(5)}) as model:
        y = pm.Data("y", np.linspace(-1.0, 2.0, 5), dims="obs")
        w = pm.Data("w", np.ones((5, 2)))
        k = pm.Data("k", np.int64(3))
        mu = pm.Normal("mu")
        sigma = pm.HalfNormal("sigma")
        pm.Deterministic("scaled", mu * k + w.sum())
        pm.Normal("obs_y", mu, sigma, observed=y, dims="obs")
    return model


def _expand(compiled, x):
    double_p = ctypes.POINTER(ctypes.c_double)
    out = np.empty(compiled.n_expanded)
    code = compiled.compiled_expand_func.ctypes(
        x.size, out.size, x.ctypes.data_as(double_p), out.ctypes.data_as(double_p),
        compiled.user_data.ctypes.data,
    )  # fmt: skip
    assert code == 0
    return out


def test_the_cached_wrappers_equal_nutpies_and_swap_data_as_nutpie_does():
    model = _model()
    ours = compile_pymc_model(model, jitter_rvs=set())
    theirs = nutpie.compile_pymc_model(model, jitter_rvs=set())
    assert ours.n_dim == theirs.n_dim and ours.n_expanded == theirs.n_expanded
    rng = np.random.default_rng(1)
    y = [0, 1, 2, 3, 9.0]
    for a, b in [(ours, theirs), (ours.with_data(y=y), theirs.with_data(y=y))]:
        for _ in range(3):
            x = rng.normal(size=ours.n_dim)
            lp_a, g_a = _native_logp(a)(x)
            lp_b, g_b = _native_logp(b)(x)
            assert lp_a == lp_b and np.array_equal(g_a, g_b)
            np.testing.assert_array_equal(_expand(a, x), _expand(b, x))
    # the swap reached the wrapper: the density moved
    x = rng.normal(size=ours.n_dim)
    assert _native_logp(ours)(x)[0] != _native_logp(ours.with_data(y=np.zeros(5)))(x)[0]
    draws = nutpie.sample(ours, draws=20, tune=20, chains=1, seed=1, progress_bar=False)
    assert draws.posterior["mu"].shape == (1, 20)


# that a second process loads both wrappers from disk is test_reproducible's: the shared
# fit's warm rerun says so, and its draws equal the cold run's to the bit
