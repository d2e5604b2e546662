"""The PyTensor forward graph against the numpy physics, and its gradient."""

import numpy as np
import pytensor
import pytensor.tensor as pt
import pytest
from reference import graph

from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid

CELL = dict(R_i=0.1, R_o=0.27, d=0.0085, rho=1140.0)
CASE = dict(
    P=1e4, S0=2729.0, tau0=300.0, r0=0.0255, mu_s=0.24, A=0.28, b=1.1, g_i=0.0647, g_o=6.5e-6
)
RINGS = np.arange(0.1 + 0.0085 / 4, 0.27 - 0.0085 / 8, 0.0085 / 2)


@pytest.mark.parametrize("inner", ["dirichlet", "zero_flux"])
@pytest.mark.parametrize("mode", ["NUMBA", "FAST_COMPILE"])
def test_compiled_graph_equals_numpy_physics(mode, inner):
    f = graph.compile_speed_profile(RINGS, mode=mode, inner=inner, **CELL)
    v = f(*CASE.values(), 0.5)  # nu: the fixed exponent (unused)
    v_np = ph.speed_profile(RINGS, inner=inner, **CELL, **CASE)
    np.testing.assert_allclose(v, v_np, rtol=1e-11)


def test_gradient_of_log_speed_matches_finite_differences():
    grid = Grid.default(0.1, 0.27, 0.0085)
    names = list(CASE)
    x = pt.dvector("x")  # log parameters
    params = {k: pt.exp(x[i]) for i, k in enumerate(names)}
    fg = graph.flow_graph(RINGS[:20], grid=grid, d=0.0085, rho=1140.0, **params)
    weights = np.linspace(1.0, 2.0, 20)
    loss = pt.sum(weights * fg.log_v_at)
    f = pytensor.function([x], [loss, pt.grad(loss, x)], mode="FAST_COMPILE")
    x0 = np.log(np.array(list(CASE.values())))
    _, g = f(x0)
    eps = 1e-6
    fd = np.array([(f(x0 + eps * e)[0] - f(x0 - eps * e)[0]) / (2 * eps) for e in np.eye(len(x0))])
    np.testing.assert_allclose(g, fd, rtol=2e-5, atol=1e-6 * np.abs(fd).max())
