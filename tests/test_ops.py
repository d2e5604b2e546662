"""TridiagonalSolve: values, adjoint gradients, backends, NaN handling and a PyMC smoke test."""

import warnings

import numpy as np
import pytensor
import pytensor.tensor as pt
import pytest
from pytensor.gradient import pushforward, verify_grad
from pytensor.link.numba.dispatch.basic import numba_funcify, numba_funcify_default_op_cache_key
from reference.tridiagonal import TridiagonalSolve, adjoint_solve, tridiagonal_solve

MODES = ["NUMBA", "FAST_COMPILE", "CVM"]


def random_system(m, seed=0):
    """Random strictly diagonally dominant tridiagonal system (an M-matrix)."""
    rng = np.random.default_rng(seed)
    lower = -rng.uniform(0.1, 1.0, m)
    upper = -rng.uniform(0.1, 1.0, m)
    diag = np.abs(lower) + np.abs(upper) + rng.uniform(0.2, 1.0, m)
    rhs = rng.normal(size=m)
    return lower, diag, upper, rhs


def dense(lower, diag, upper):
    return np.diag(diag) + np.diag(lower[1:], -1) + np.diag(upper[:-1], 1)


def symbolic_inputs():
    return [pt.vector(name, dtype="float64") for name in ("lower", "diag", "upper", "rhs")]


def compile_value_and_grads(mode):
    """f(lower, diag, upper, rhs, w) -> (x, d(w.x)/dlower, .../ddiag, .../dupper, .../drhs)."""
    inputs = symbolic_inputs()
    w = pt.vector("w", dtype="float64")
    x = tridiagonal_solve(*inputs)
    grads = pytensor.grad((w * x).sum(), inputs)
    return pytensor.function([*inputs, w], [x, *grads], mode=mode)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("m", [1, 2, 5, 500])
def test_solution_matches_dense_solve(m, mode):
    lower, diag, upper, rhs = random_system(m, seed=m)
    # unused corners may hold anything
    lower[0], upper[-1] = 7.0, -3.0
    inputs = symbolic_inputs()
    f = pytensor.function(inputs, tridiagonal_solve(*inputs), mode=mode)
    x = f(lower, diag, upper, rhs)
    expected = np.linalg.solve(dense(lower, diag, upper), rhs)
    assert x.dtype == np.float64
    assert x.shape == (m,)
    np.testing.assert_allclose(x, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("mode", MODES)
def test_adjoint_solve_is_transposed_solve(mode):
    lower, diag, upper, rhs = random_system(9, seed=3)
    inputs = symbolic_inputs()
    f = pytensor.function(inputs, adjoint_solve(*inputs), mode=mode)
    expected = np.linalg.solve(dense(lower, diag, upper).T, rhs)
    np.testing.assert_allclose(f(lower, diag, upper, rhs), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("mode", MODES)
def test_gradients_match_closed_form(mode):
    lower, diag, upper, rhs = random_system(7, seed=11)
    w = np.random.default_rng(5).normal(size=7)
    x, g_lower, g_diag, g_upper, g_rhs = compile_value_and_grads(mode)(lower, diag, upper, rhs, w)
    a = dense(lower, diag, upper)
    lam = np.linalg.solve(a.T, w)
    # d(w.x)/dA = -lam x^T, read off on the three diagonals
    full = -np.outer(lam, x)
    np.testing.assert_allclose(g_rhs, lam, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(g_diag, np.diag(full), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(g_lower, np.r_[0.0, np.diag(full, -1)], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(g_upper, np.r_[np.diag(full, 1), 0.0], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("mode", ["NUMBA", "FAST_COMPILE"])
@pytest.mark.parametrize("m", [1, 5, 40])
def test_verify_grad_all_inputs(m, mode):
    point = list(random_system(m, seed=20 + m))
    verify_grad(
        tridiagonal_solve,
        point,
        n_tests=3,
        rng=np.random.default_rng(m),
        mode=mode,
        abs_tol=1e-7,
        rel_tol=1e-6,
    )


def test_second_derivative_by_central_difference():
    """The pullback is itself differentiable (it reuses the Op)."""
    lower, diag, upper, rhs = random_system(6, seed=2)
    d = pt.vector("d", dtype="float64")
    x = tridiagonal_solve(lower, d, upper, rhs)
    g = pytensor.grad((x**2).sum(), d)
    hess_vec = pytensor.grad((g * np.arange(6.0)).sum(), d)
    f_g = pytensor.function([d], g, mode="NUMBA")
    f_hv = pytensor.function([d], hess_vec, mode="NUMBA")
    eps = 1e-6
    direction = np.zeros(6)
    direction[2] = 1.0
    fd = (f_g(diag + eps * direction) - f_g(diag - eps * direction)) / (2 * eps)
    np.testing.assert_allclose(f_hv(diag)[2], fd @ np.arange(6.0), rtol=1e-6)


def test_pushforward_matches_dense_formula_and_pullback():
    """Op.pushforward: dx = A^-1 (drhs - dA x); also per input against pullback-based JVPs.

    (PyTensor 3.3.8's pullback-based ``pushforward`` with several ``wrt`` keeps only the
    last tangent's contribution even for elementwise graphs, so it is compared per input.)
    """
    lower, diag, upper, rhs = random_system(8, seed=4)
    rng = np.random.default_rng(9)
    tangents_val = [rng.normal(size=8) for _ in range(4)]
    inputs = symbolic_inputs()
    tangents = [pt.vector(f"t{i}", dtype="float64") for i in range(4)]
    x = tridiagonal_solve(*inputs)
    direct = pushforward(x, inputs, tangents, use_op_pushforward=True)
    per_input = [
        pushforward(x, inp, tan, use_op_pushforward=use)
        for inp, tan in zip(inputs, tangents, strict=True)
        for use in (True, False)
    ]
    f = pytensor.function([*inputs, *tangents], [direct, *per_input], mode="NUMBA")
    direct_val, *per_input_val = f(lower, diag, upper, rhs, *tangents_val)
    a = dense(lower, diag, upper)
    x_val = np.linalg.solve(a, rhs)
    d_a = dense(*tangents_val[:3])
    expected = np.linalg.solve(a, tangents_val[3] - d_a @ x_val)
    np.testing.assert_allclose(direct_val, expected, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(sum(per_input_val[::2]), expected, rtol=1e-12, atol=1e-13)
    for op_jvp, pullback_jvp in zip(per_input_val[::2], per_input_val[1::2], strict=True):
        np.testing.assert_allclose(op_jvp, pullback_jvp, rtol=1e-12, atol=1e-13)


def test_numba_matches_python_values_and_gradients():
    lower, diag, upper, rhs = random_system(500, seed=8)
    w = np.random.default_rng(1).normal(size=500)
    numba_out = compile_value_and_grads("NUMBA")(lower, diag, upper, rhs, w)
    python_out = compile_value_and_grads("FAST_COMPILE")(lower, diag, upper, rhs, w)
    c_out = compile_value_and_grads("CVM")(lower, diag, upper, rhs, w)
    for a, b, c in zip(numba_out, python_out, c_out, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(c, b, rtol=1e-13, atol=1e-15)


CASES = ["zero_first_pivot", "zero_later_pivot", "nan_rhs", "inf_diag", "nan_lower", "inf_upper"]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", CASES)
def test_singular_or_nonfinite_gives_nan(case, mode):
    lower, diag, upper, rhs = random_system(5, seed=1)
    if case == "zero_first_pivot":
        diag[0], upper[0] = 0.0, 0.0  # first row identically zero: singular
    elif case == "zero_later_pivot":
        # rows 0 and 1 both read [1, 1, 0, ...]: singular, the second pivot is exactly zero
        diag[0], upper[0], lower[1], diag[1], upper[1] = 1.0, 1.0, 1.0, 1.0, 0.0
    elif case == "nan_rhs":
        rhs[3] = np.nan
    elif case == "inf_diag":
        diag[2] = np.inf
    elif case == "nan_lower":
        lower[4] = np.nan
    else:
        upper[1] = np.inf
    inputs = symbolic_inputs()
    w = pt.vector("w", dtype="float64")
    x = tridiagonal_solve(*inputs)
    grads = pytensor.grad((w * x).sum(), inputs)
    f = pytensor.function([*inputs, w], [x, *grads], mode=mode)
    with np.errstate(all="raise"):  # nothing may raise: NaN is the answer
        x_val, g_lower, g_diag, g_upper, _g_rhs = f(lower, diag, upper, rhs, np.ones(5))
    assert x_val.shape == (5,)
    assert np.all(np.isnan(x_val))
    # gradients involving x are NaN too (d/drhs = lam only depends on A)
    assert np.all(np.isnan(g_diag))
    assert np.all(np.isnan(g_lower[1:])) and np.all(np.isnan(g_upper[:-1]))


@pytest.mark.parametrize("mode", MODES)
def test_unused_corners_are_ignored_even_if_nan(mode):
    lower, diag, upper, rhs = random_system(6, seed=7)
    expected = np.linalg.solve(dense(lower, diag, upper), rhs)
    lower[0], upper[-1] = np.nan, np.inf
    inputs = symbolic_inputs()
    f = pytensor.function(inputs, tridiagonal_solve(*inputs), mode=mode)
    np.testing.assert_allclose(f(lower, diag, upper, rhs), expected, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("mode", MODES)
def test_length_mismatch_raises(mode):
    inputs = symbolic_inputs()
    f = pytensor.function(inputs, tridiagonal_solve(*inputs), mode=mode)
    with pytest.raises(ValueError, match="equal length"):
        f(np.zeros(3), np.ones(4), np.zeros(4), np.ones(4))


def test_make_node_checks_and_casts():
    with pytest.raises(ValueError, match="vector"):
        tridiagonal_solve(np.zeros((2, 2)), np.ones(2), np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match="different lengths"):
        tridiagonal_solve(np.zeros(3), np.ones(4), np.zeros(4), np.ones(4))
    x = tridiagonal_solve(
        pt.vector("a", dtype="float32"), np.ones(4), np.zeros(4, dtype=int), np.ones(4)
    )
    assert x.type.dtype == "float64"
    assert x.type.shape == (4,)
    assert all(inp.type.dtype == "float64" for inp in x.owner.inputs)


def test_infer_shape_removes_the_solve():
    inputs = symbolic_inputs()
    f = pytensor.function(inputs, tridiagonal_solve(*inputs).shape, mode="NUMBA")
    assert not any(isinstance(n.op, TridiagonalSolve) for n in f.maker.fgraph.apply_nodes)
    assert tuple(f(np.zeros(3), np.ones(3), np.zeros(3), np.ones(3))) == (3,)


def test_numba_dispatch_registered():
    op = TridiagonalSolve()
    assert numba_funcify.dispatch(TridiagonalSolve) is not numba_funcify.dispatch(object)
    dispatch = numba_funcify_default_op_cache_key.dispatch(TridiagonalSolve)
    assert dispatch is not numba_funcify_default_op_cache_key.dispatch(object)
    node = op.make_node(*symbolic_inputs())
    func, salt = dispatch(op, node=node)
    assert callable(func)
    assert isinstance(salt, int)


@pytest.mark.parametrize("mode", ["NUMBA", None])
def test_numba_compilation_emits_no_warnings(mode):
    """No object-mode fallback (nor any other warning) when compiling value and gradient."""
    lower, diag, upper, rhs = random_system(30, seed=6)
    scale = pt.scalar("scale", dtype="float64")
    d = pt.vector("d", dtype="float64")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        x = tridiagonal_solve(lower, d, upper, scale * rhs)
        cost = pt.sum(pt.log1p(x**2))
        f = pytensor.function([scale, d], [cost, *pytensor.grad(cost, [scale, d])], mode=mode)
        f(np.float64(2.0), diag)
    assert [str(w.message) for w in caught] == []
    assert any(isinstance(n.op, TridiagonalSolve) for n in f.maker.fgraph.apply_nodes)


def test_pymc_model_samples_with_nutpie():
    pm = pytest.importorskip("pymc")
    pytest.importorskip("nutpie")
    lower, diag, upper, rhs = random_system(20, seed=12)
    true_scale = 1.7
    rng = np.random.default_rng(3)
    x_true = np.linalg.solve(dense(lower, diag, upper), true_scale * rhs)
    observed = x_true + 0.01 * rng.normal(size=20)
    with pm.Model():
        scale = pm.Normal("scale", mu=0.0, sigma=5.0)
        x = tridiagonal_solve(lower, diag, upper, scale * rhs)
        pm.Normal("obs", mu=x, sigma=0.01, observed=observed)
        idata = pm.sample(
            draws=50,
            tune=50,
            chains=1,
            random_seed=1,
            progressbar=False,
            nuts_sampler="nutpie",
        )
    draws = np.asarray(idata.posterior["scale"]).ravel()
    assert draws.size == 50
    assert np.all(np.isfinite(draws))
    assert abs(draws.mean() - true_scale) < 0.05
