"""A held-out dataset's log density given its particle type's parameters.

``log p(y_h, eta | theta)`` of one dataset under a spec, as a function of its nuisance
parameters ``eta`` in the model's unconstrained coordinates (Jacobians included), with
the particle-level parameters ``theta`` (mu_s, A, b, nu) set from outside: the model of
that dataset alone (:func:`bayes_rheo.inference.model.build_model`) with ``theta``
intervened on (``pm.do``, the particle level pruned), compiled once as the sampler's
log density (:func:`bayes_rheo.inference.native.compile_pymc_model`) and evaluated for
any ``theta`` by swapping its shared values. What exact leave-one-dataset-out
integrates (:mod:`bayes_rheo.analysis.lodo`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import pymc as pm

from bayes_rheo.inference.fit import exact_arithmetic
from bayes_rheo.inference.model import build_model, initial_values
from bayes_rheo.inference.native import compile_pymc_model
from bayes_rheo.inference.start import _native_logp
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.spec import PARAMETERS, ModelSpec
from bayes_rheo.problem import resolve

#: Particle-level parameters a held-out dataset's density is conditioned on (the spec's).
PARTICLE_LEVEL = PARAMETERS


@dataclass(frozen=True)
class HeldOutDensity:
    """``log p(y_h, eta | theta)`` of one dataset, compiled (:func:`heldout_density`).

    Attributes
    ----------
    dataset : str
        The dataset's name.
    parameters : tuple of str
        The particle-level parameters it is conditioned on (of :data:`PARTICLE_LEVEL`,
        those the spec has).
    nuisances : tuple of str
        Its free variables (unconstrained value variables), in the order of ``x``.
    x0 : ndarray
        A data-based start for the search of the mode in ``eta``.
    """

    dataset: str
    parameters: tuple[str, ...]
    nuisances: tuple[str, ...]
    x0: np.ndarray
    _compiled: object

    def at(self, theta: Mapping[str, float]) -> Callable[[np.ndarray], tuple[float, np.ndarray]]:
        """Return ``x -> (log p(y_h, eta(x) | theta), gradient in x)`` at these parameters."""
        missing = [name for name in self.parameters if name not in theta]
        if missing:
            raise KeyError(f"held-out {self.dataset}: no value for {', '.join(missing)}")
        values = {name: np.array([float(theta[name])]) for name in self.parameters}
        compiled = self._compiled.with_data(**values)
        logp_grad = _native_logp(compiled)
        # the C function reads the shared arrays by their addresses: keep them alive
        logp_grad.compiled = compiled
        return logp_grad


def heldout_density(dataset: Dataset, spec: ModelSpec) -> HeldOutDensity:
    """Compile the log density of ``dataset`` alone under ``spec``, its particle level set.

    The dataset's inner wall gets the regime the spec's boundary mode gives it on its own
    data (:func:`bayes_rheo.problem.observation.inner_wall_regimes` looks at one dataset
    at a time), as in any fit that contains it.
    """
    problem = resolve([dataset], spec)
    model = build_model(problem)
    parameters = tuple(name for name in PARTICLE_LEVEL if name in model.named_vars)
    fixed = pm.do(model, {name: np.ones(1) for name in parameters}, prune_vars=True)
    free = {rv.name for rv in fixed.free_RVs}
    start = {k: v for k, v in initial_values(problem).items() if k in free}
    with exact_arithmetic():
        compiled = compile_pymc_model(fixed, initial_points=start, jitter_rvs=set())
    x0 = np.asarray(compiled.initial_point_func(0), dtype=float)
    nuisances = tuple(v.name for v in fixed.value_vars)
    return HeldOutDensity(dataset.name, parameters, nuisances, x0, compiled)
