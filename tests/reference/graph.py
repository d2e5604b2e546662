"""The forward model as a PyTensor graph (the layer between physics and the PyMC model).

Nothing is re-derived here: the discretisation is :mod:`bayes_rheo.forward.physics` and the
modules it solves with (:mod:`~bayes_rheo.forward.numerov`, :mod:`~bayes_rheo.forward.speed`),
called with ``xp=pytensor.tensor``; the only new piece is the tridiagonal solve, a PyTensor Op with
an adjoint gradient and a numba implementation (:mod:`bayes_rheo.inference.ops`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytensor
import pytensor.tensor as pt

from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.numerov import BoundaryMode
from bayes_rheo.forward.params import FLOW_PARAMS
from bayes_rheo.forward.speed import HermiteInterpolator, angular_velocity
from reference.tridiagonal import tridiagonal_solve


@dataclass
class FlowGraph:
    """Symbolic fields of one forward solve.

    Attributes
    ----------
    mu, g, gammadot, v : TensorVariable
        Stress ratio [-], fluidity [1/s], shear rate [1/s] and speed [m/s] at the nodes.
    v_at : TensorVariable
        Speed at the requested radii [m/s].
    log_v_at : TensorVariable
        Its logarithm, safe where the speed underflows (clipped at 1e-300 m/s).
    """

    mu: pt.TensorVariable
    g: pt.TensorVariable
    gammadot: pt.TensorVariable
    v: pt.TensorVariable
    v_at: pt.TensorVariable
    log_v_at: pt.TensorVariable


def flow_graph(
    r_eval,
    *,
    grid: Grid,
    d,
    rho,
    P,
    S0,
    tau0,
    r0,
    mu_s,
    A,
    b,
    g_i,
    g_o,
    nu=0.5,
    inner: BoundaryMode = "dirichlet",
    outer: BoundaryMode = "dirichlet",
    rheology: str = "cooperative",
    exponent: str = "fixed",
) -> FlowGraph:
    """Build the forward model for scalar symbolic parameters.

    Parameters
    ----------
    r_eval : array
        Radii at which the speed is wanted [m] (constants, inside [R_i, R_o)).
    grid : Grid
        The grid (constant).
    d, rho : float
        Grain diameter [m] and density [kg/m^3] (constants).
    P, S0, tau0, r0, mu_s, A, b, g_i, g_o, nu : scalar tensors or floats
        As in :func:`bayes_rheo.forward.physics.solve_flow`.
    inner, outer : {"dirichlet", "zero_flux"}
        Boundary modes.
    rheology : {"cooperative"}
        The only one with a field equation to build.
    exponent : {"fixed", "free"}
        ``"fixed"``: the cooperative length's exponent is 1/2 and ``nu`` is unused.

    Returns
    -------
    FlowGraph
    """
    if rheology != "cooperative":
        raise ValueError(
            f"unknown rheology {rheology!r}; expected 'cooperative' (the local one's "
            "reference is the exact quadrature of bayes_rheo.forward.physics)"
        )
    mu, _, g = ph.fluidity_field(
        grid=grid,
        d=d,
        rho=rho,
        P=P,
        S0=S0,
        tau0=tau0,
        r0=r0,
        mu_s=mu_s,
        A=A,
        b=b,
        g_i=g_i,
        g_o=g_o,
        inner=inner,
        outer=outer,
        nu=nu if exponent == "free" else 0.5,
        solve=tridiagonal_solve,
        xp=pt,
    )
    return _finish(r_eval, grid, mu, g)


def _finish(r_eval, grid, mu, g) -> FlowGraph:
    gammadot = mu * g
    v = grid.r * angular_velocity(gammadot, grid=grid, xp=pt)
    interp = HermiteInterpolator(grid, r_eval)
    v_at = interp(v, gammadot, grid=grid, xp=pt)
    return FlowGraph(mu, g, gammadot, v, v_at, pt.log(pt.maximum(v_at, 1e-300)))


_PARAMS = FLOW_PARAMS


def compile_speed_profile(r_eval, *, R_i, R_o, d, rho, grid=None, mode=None, **modes):
    """Compile ``v(r_eval)`` as a function of the ten flow parameters.

    Parameters
    ----------
    r_eval : array
        Radii [m].
    R_i, R_o, d, rho : float
        Cell radii [m], grain diameter [m], density [kg/m^3].
    grid : Grid, optional
        Default ``Grid.default(R_i, R_o, d)``.
    mode : str, optional
        PyTensor compilation mode (default: PyTensor's, i.e. numba).
    **modes
        ``inner`` / ``outer`` boundary modes.

    Returns
    -------
    callable
        ``f(P, S0, tau0, r0, mu_s, A, b, g_i, g_o, nu) -> v`` [m/s].
    """
    grid = grid or Grid.default(R_i, R_o, d)
    if not (np.isclose(grid.R_i, R_i) and np.isclose(grid.R_o, R_o)):
        raise ValueError("grid radii do not match R_i, R_o")
    args = [pt.dscalar(name) for name in _PARAMS]
    fg = flow_graph(
        np.asarray(r_eval, dtype=float),
        grid=grid,
        d=d,
        rho=rho,
        **dict(zip(_PARAMS, args, strict=True)),
        **modes,
    )
    return pytensor.function(args, fg.v_at, mode=mode, on_unused_input="ignore")


def graph_log_speed(problem, params, rows):
    """``log v`` at the rings of the datasets ``rows``: one reference graph per dataset.

    A stand-in for :func:`bayes_rheo.inference.model.kernel_log_speed`, for
    ``build_model(problem, log_speed=graph_log_speed)``.
    """
    spec = problem.spec
    inner, outer = problem.modes
    out = []
    for i, j in enumerate(rows):
        ds = problem.datasets[j]
        grid = Grid.default(ds.R_i, ds.R_o, ds.d, spec.solver.cells_per_grain)
        fg = flow_graph(
            problem.rings[j],
            grid=grid,
            d=ds.d,
            rho=ds.rho,
            **{name: params[i, c] for c, name in enumerate(FLOW_PARAMS)},
            inner=inner,
            outer=outer,
            rheology=spec.rheology,
            exponent=spec.exponent,
        )
        out.append(fg.log_v_at)
    return pt.concatenate(out)
