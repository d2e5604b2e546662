"""The observation model, numpy only: what each measurement is a noisy reading of.

- which rings enter the likelihood (:func:`ring_mask`), the observed ``log v`` above
  the tracking floor (:func:`observed_log_speed`) and every Gaussian measurement block
  (:func:`measurements`; written once, evaluated symbolically by the PyMC model and in
  numpy on posterior draws);
- the walls: boundary modes as the solver sees them (:func:`wall_modes`), which wall
  fluidities are parameters (:func:`sampled_walls`) and the value used where not
  (:func:`unsampled_wall_fluidity`, from the data for a ``fixed`` wall), and whether
  an inner wall flows at its local fluidity or creeps below it (:func:`inner_wall_regimes`).

The kernel's inputs of posterior draws are the resolved problem's
(:meth:`bayes_rheo.problem.FitProblem.flow_parameters`, ``kernel_inputs``), which builds
on this module and not the other way round.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np
from scipy.special import ndtr

from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.params import STRESS_PARAMS
from bayes_rheo.io.datasets import Dataset, data_error
from bayes_rheo.io.spec import ModelSpec


def shear_rate_from_speed(dv_dr, v, r):
    """``gammadot = |dv/dr - v/r| / 2`` in the Couette cell [1/s]."""
    return 0.5 * np.abs(dv_dr - v / r)


def wall_fluidity_from_data(ds: Dataset, wall: str) -> float:
    """Fluidity at a wall estimated from the two rings nearest to it [1/s].

    ``g = gammadot / mu`` with ``gammadot = |dv/dr - v/r| / 2`` by a one-sided
    difference and ``mu`` from the measured wall stresses (the paper's way).

    Parameters
    ----------
    ds : Dataset
        The dataset.
    wall : {"inner", "outer"}
        Which wall.

    Returns
    -------
    float
    """
    r, v = ds.r, ds.v
    idx = [0, 1] if wall == "inner" else [-2, -1]
    (r1, r2), (v1, v2) = r[idx], v[idx]
    rw = r1 if wall == "inner" else r2
    vw = v1 if wall == "inner" else v2
    gammadot = shear_rate_from_speed((v2 - v1) / (r2 - r1), vw, rw)
    tau = ds.tau_i if wall == "inner" else ds.tau_o
    if tau is None:
        raise data_error(
            ds.path / "meta.toml",
            f"stress.tau_{wall[0]}",
            "boundary mode 'fixed' needs the wall stress (the wall stress ratio), "
            f"which dataset {ds.name} does not have",
        )
    return float(gammadot / (tau / ds.P))


def observed_log_speed(log_v, floor, rel, extra, xp: ModuleType = np):
    """Mean and standard deviation of the measured ``log v`` at the rings.

    The observed speed is ``|true speed + tracking noise|``: above a floor of the
    tracking noise's size, ``log`` of ``sqrt(v^2 + floor^2)``. The spread is the
    reported relative error ``rel = v_se / v`` and a latent extra scale, in quadrature.
    ``xp`` is numpy or ``pytensor.tensor`` (the likelihood and the predictive share it).
    """
    mean = 0.5 * xp.logaddexp(2.0 * log_v, 2.0 * xp.log(floor))
    return mean, xp.sqrt(rel**2 + extra**2)


def ring_mask(ds: Dataset) -> np.ndarray:
    """Rings strictly inside the cell (the likelihood's ``ring`` dim)."""
    return (ds.r > ds.R_i) & (ds.r < ds.R_o)


def sampled_walls(spec: ModelSpec) -> tuple[str, ...]:
    """Wall fluidities that are model quantities: ``g_i``, ``g_o`` of a field equation's walls.

    A ``latent`` wall is sampled; a ``local`` inner wall is a function of the parameters
    (``g_loc(R_i)``); ``auto`` is one or the other per dataset. A ``fixed`` wall
    takes its fluidity from the data, a ``zero_flux`` wall has none, and
    the local rheology has no fluidity equation: none of these is a parameter.
    """
    if not spec.nonlocal_rheology:
        return ()
    walls = (("g_i", spec.boundary.inner), ("g_o", spec.boundary.outer))
    return tuple(key for key, mode in walls if mode in ("latent", "local", "auto"))


def unsampled_wall_fluidity(ds: Dataset, spec: ModelSpec, key: str) -> float:
    """Return the wall fluidity used where it is not sampled (see :func:`sampled_walls`).

    From the data for a ``fixed`` wall; 0 where the forward model does not use it.
    """
    wall = "inner" if key == "g_i" else "outer"
    if spec.nonlocal_rheology and getattr(spec.boundary, wall) == "fixed":
        return wall_fluidity_from_data(ds, wall)
    return 0.0


#: How far above the b prior's median (in prior sds of log b) the b that would put an
#: inner wall at its local fluidity may lie for :func:`inner_wall_regimes` to call it
#: flowing: 3 sds is b <= 8 with the default prior; creeping walls need b ~ 20-250.
REGIME_B_SDS = 3.0


@dataclass(frozen=True)
class WallRegime:
    """Whether a dataset's inner wall flows at its local fluidity, and the evidence.

    ``b_needed = (mu_w - mu_s) / I_w``: the slope of mu(I) that would put the wall at its
    local fluidity, from the measured wall stress ratio ``mu_w = tau_i / P``, the slow
    run's ``mu_s`` (the prior median without one) and the wall's inertial number
    ``I_w = mu_w g T`` from the speed data of the two rings nearest the wall.
    ``regime`` is ``local`` or ``latent`` where the spec or the data decide, ``either``
    where the fit weighs the two (an ``auto`` wall a b the prior allows would put local).
    """

    dataset: str
    regime: str  # "local", "latent" or "either"
    b_needed: float | None
    reason: str

    @property
    def may_be_local(self) -> bool:
        """Whether the model gives this wall a local regime (alone or in the mixture)."""
        return self.regime in ("local", "either")


def regime_b_max(spec: ModelSpec) -> float:
    """Return the largest b an ``auto`` wall may need to be called local.

    The b prior's ``median exp(REGIME_B_SDS sigma)``.
    """
    return spec.priors.b.median * float(np.exp(REGIME_B_SDS * spec.priors.b.sigma))


def wall_b_needed(mu_w, mu_s, I_w):
    """``(mu_w - mu_s) / I_w``: the b that puts a wall at its local fluidity (inf if I_w <= 0)."""
    I_w = np.asarray(I_w, dtype=float)
    return np.where(I_w > 0, (mu_w - mu_s) / np.where(I_w > 0, I_w, 1.0), np.inf)


def local_call_probability(mu_w, mu_w_se, mu_s, mu_s_se, I_w, b_max):
    """Probability that :func:`inner_wall_regimes` calls a wall local, given its truth.

    The rule calls a wall local when ``0 < (mu_w - mu_s) / I_w <= b_max`` from the
    measured wall stress ratio and the slow run's mu_s; with Gaussian errors of sd
    ``mu_w_se`` and ``mu_s_se`` on those two (the error of ``I_w``, from the two rings
    next to the wall, is left out) the probability is that of
    ``0 < mu_w - mu_s <= b_max I_w`` for a Gaussian difference. What the design
    predicts for a run's fit, and the rule's own uncertainty for a measured wall.
    """
    mean = np.asarray(mu_w, dtype=float) - mu_s
    sd = np.sqrt(np.asarray(mu_w_se, dtype=float) ** 2 + np.asarray(mu_s_se, dtype=float) ** 2)
    sd = np.maximum(sd, 1e-12)
    upper = b_max * np.maximum(np.asarray(I_w, dtype=float), 0.0)
    return np.clip(ndtr((upper - mean) / sd) - ndtr(-mean / sd), 0.0, 1.0)


def inner_wall_regimes(datasets: Sequence[Dataset], spec: ModelSpec) -> tuple[WallRegime, ...]:
    """Per dataset, the inner wall of boundary mode ``auto``: ``latent``, ``local`` or ``either``.

    A rate-controlled creeping wall is held far below its local fluidity (the grains
    cannot shear faster than the wall drives them; it would need b of tens to
    hundreds, beyond ``median exp(REGIME_B_SDS sigma)`` of the b prior) or below yield:
    ``latent``, a fluidity of its own that does not involve b. Without a wall stress
    there is nothing to decide from: ``latent``. A wall whose measured stress and
    shear rate a b the prior allows would put at its local fluidity is ``local`` (the
    rule's call) or, where the spec gives the regime's prior ``[priors.wall_offset]``
    (``models/wall_mixture.toml``), ``either``: it may yield and sit at g_loc(R_i)
    (then it carries b) or be transitional, sheared less than the local rheology asks
    of its stress, which one run cannot tell from a local wall with a larger b (the rule
    calls such walls local; BENCHMARKS.md measures what that costs); the fit weighs both
    regimes
    (:func:`bayes_rheo.inference.model.build_model`), the type's other runs deciding.
    """
    pri = spec.priors
    b_max = regime_b_max(spec)
    out = []
    for ds in datasets:
        if spec.boundary.inner != "auto":
            mode = "local" if spec.boundary.inner == "local" else "latent"
            out.append(WallRegime(ds.name, mode, None, f'[boundary] inner = "{mode}"'))
            continue
        if ds.tau_i is None:
            out.append(WallRegime(ds.name, "latent", None, "no wall stress tau_i to decide from"))
            continue
        mu_w = ds.tau_i / ds.P
        mu_s = ds.slow_mu_s if ds.slow_mu_s is not None else pri.mu_s.median
        T = ph.microscopic_time(ds.d, ds.rho, ds.P)
        I_w = mu_w * wall_fluidity_from_data(ds, "inner") * T
        b_needed = float(wall_b_needed(mu_w, mu_s, I_w))
        if 0 < b_needed <= b_max and pri.wall_offset is None:
            # without the regime's prior (the default spec) such a wall is taken local
            regime, why = "local", f"flows at its local fluidity (b = {b_needed:.2g} would do)"
        elif 0 < b_needed <= b_max:
            regime = "either"
            why = f"local (b = {b_needed:.2g} would do) or transitional: the fit weighs both"
        elif b_needed <= 0:
            regime, why = "latent", f"below yield (mu_w / mu_s = {mu_w / mu_s:.3f})"
        else:
            regime = "latent"
            why = f"creeps below its local fluidity (it would need b = {b_needed:.2g})"
        out.append(WallRegime(ds.name, regime, float(b_needed), why))
    return tuple(out)


def wall_modes(spec: ModelSpec) -> tuple[str, str]:
    """Return the forward boundary modes (``latent`` and ``fixed`` are Dirichlet walls)."""
    inner = "zero_flux" if spec.boundary.inner == "zero_flux" else "dirichlet"
    outer = "zero_flux" if spec.boundary.outer == "zero_flux" else "dirichlet"
    return inner, outer


#: Measurements that depend on the inner wall's regime (its stress and fluidity).
WALL_DEPENDENT = ("log_v", "tau_i_obs", "tau_o_obs", "tau_r_obs")


@dataclass(frozen=True)
class Measurement:
    """One Gaussian observation block of the model: ``observed ~ Normal(mu, sigma)``.

    Attributes
    ----------
    name : str
        The observed variable (``log_v``, ``P_obs``, ...).
    data_name : str
        Its ``pm.Data`` container.
    dim, labels : str, list of str
        Its dimension and coordinate labels.
    mu, sigma : tensor or ndarray
        Mean and standard deviation (symbolic in the model; arrays with leading draw
        axes in :func:`bayes_rheo.inference.fit.add_observation_groups`).
    observed : ndarray
        The data.
    """

    name: str
    data_name: str
    dim: str
    labels: list
    mu: object
    sigma: object
    observed: np.ndarray


def measurements(datasets: Sequence[Dataset], latent: dict, xp: ModuleType = np):
    """Every measurement of ``datasets`` with its mean and spread under the latent values.

    The one description of the likelihood: :func:`build_model` makes a ``pm.Normal`` of
    each (``xp=pytensor.tensor``, latent values symbolic, shape ``(dataset,)``), and the
    post-processing evaluates the same expressions on posterior draws (``xp=numpy``,
    shape ``(..., dataset)``) for the pointwise log-likelihood and the posterior
    predictive, with no compilation.

    Parameters
    ----------
    datasets : sequence of Dataset
        The datasets, in the model's order.
    latent : dict
        ``log_v_at`` (the forward model at the rings, dim ``ring``), ``v_floor``,
        ``log_v_extra_sd``, ``P``, ``S0``, ``tau0``, ``r0``, ``phi0``, ``phi_i`` (dim
        ``dataset``) and ``mu_s`` (dim ``particle``).
    xp : module
        numpy or pytensor.tensor.

    Returns
    -------
    list of Measurement
    """
    return [
        *_speed(datasets, latent, xp),
        *_pressure_and_wall_stresses(datasets, latent, xp),
        *_profiles(datasets, latent, xp),
        *_slow_run(datasets, latent),
    ]


def _block(name, dim, labels, mu, sigma, observed) -> Measurement:
    sigma = np.asarray(sigma, dtype=float) if isinstance(sigma, list) else sigma
    return Measurement(
        name, f"{name.removesuffix('_obs')}_data", dim, labels, mu, sigma,
        np.asarray(observed, float),
    )  # fmt: skip


def _speed(datasets, latent, xp) -> list[Measurement]:
    """Measure log v at every ring inside the cell, above the tracking floor."""
    masks = [ring_mask(ds) for ds in datasets]
    rel = np.concatenate([ds.v_se[m] / ds.v[m] for ds, m in zip(datasets, masks, strict=True)])
    ring_dataset = np.repeat(np.arange(len(datasets)), [int(m.sum()) for m in masks])
    mu_log_v, log_sd = observed_log_speed(
        latent["log_v_at"],
        latent["v_floor"][..., ring_dataset],
        rel,
        latent["log_v_extra_sd"][..., ring_dataset],
        xp=xp,
    )
    # A failed solve (NaN) is a rejected point: an infinite mean gives a log
    # probability of -inf, never NaN.
    solved = xp.all(xp.isfinite(mu_log_v), axis=-1, keepdims=True)
    labels = [
        f"{ds.name}/{i}"
        for ds, m in zip(datasets, masks, strict=True)
        for i in range(int(m.sum()))
    ]
    observed = np.concatenate([np.log(ds.v[m]) for ds, m in zip(datasets, masks, strict=True)])
    return [_block("log_v", "ring", labels, xp.where(solved, mu_log_v, np.inf), log_sd, observed)]


def _pressure_and_wall_stresses(datasets, latent, xp) -> list[Measurement]:
    """Measure P of every dataset and the wall stresses (Eq. 9) where given."""
    names = [ds.name for ds in datasets]
    P, S0, tau0, r0 = (latent[key] for key in STRESS_PARAMS)
    out = [
        _block(
            "P_obs", "dataset", names, P, [ds.P_se for ds in datasets], [ds.P for ds in datasets]
        )
    ]
    has_i = [j for j, ds in enumerate(datasets) if ds.tau_i is not None]
    if has_i:
        out.append(
            _block(
                "tau_i_obs", "dataset_tau_i", [names[j] for j in has_i], S0[..., has_i],
                [datasets[j].tau_i_se for j in has_i], [datasets[j].tau_i for j in has_i],
            )
        )  # fmt: skip
    has_o = [j for j, ds in enumerate(datasets) if ds.tau_o is not None]
    if has_o:
        tau_o = xp.stack(
            [
                ph.shear_stress(
                    datasets[j].R_o, R_i=datasets[j].R_i, S0=S0[..., j], tau0=tau0[..., j],
                    r0=r0[..., j], xp=xp,
                )
                for j in has_o
            ],
            axis=-1,
        )  # fmt: skip
        out.append(
            _block(
                "tau_o_obs", "dataset_tau_o", [names[j] for j in has_o], tau_o,
                [datasets[j].tau_o_se for j in has_o], [datasets[j].tau_o for j in has_o],
            )
        )  # fmt: skip
    return out


def _profiles(datasets, latent, xp) -> list[Measurement]:
    """Measure the phi(r), tau(r) and P(r) profiles (Eq. 8, 9) where a dataset has them."""
    P, S0, tau0, r0 = (latent[key] for key in STRESS_PARAMS)
    predictors = {
        "phi": lambda j, r: ph.packing_fraction(
            r, R_i=datasets[j].R_i, phi0=latent["phi0"][..., j, None], r0=r0[..., j, None],
            phi_i=latent["phi_i"][..., j, None], xp=xp,
        ),
        "tau": lambda j, r: ph.shear_stress(
            r, R_i=datasets[j].R_i, S0=S0[..., j, None], tau0=tau0[..., j, None],
            r0=r0[..., j, None], xp=xp,
        ),
        "P": lambda j, r: P[..., j, None] + 0.0 * r,
    }  # fmt: skip
    out = []
    for column, predict in predictors.items():
        mus, obs, ses, labels = [], [], [], []
        for j, ds in enumerate(datasets):
            if not ds.has(column):
                continue
            values = ds.profiles[column].to_numpy(dtype=float)
            keep = np.isfinite(values)
            mus.append(predict(j, ds.r[keep]))
            obs.append(values[keep])
            ses.append(ds.profiles[f"{column}_se"].to_numpy(dtype=float)[keep])
            labels.extend(f"{ds.name}/{i}" for i in range(int(keep.sum())))
        if mus:
            out.append(
                _block(
                    f"{column}_r_obs", f"{column}_ring", labels, xp.concatenate(mus, axis=-1),
                    np.concatenate(ses), np.concatenate(obs),
                )
            )  # fmt: skip
    return out


def _slow_run(datasets, latent) -> list[Measurement]:
    """Measure the slow-run mu_s of a particle type, where a dataset reports it."""
    particles = sorted({ds.particle for ds in datasets})
    k = np.array([particles.index(ds.particle) for ds in datasets])
    has_slow = [j for j, ds in enumerate(datasets) if ds.slow_mu_s is not None]
    if not has_slow:
        return []
    return [
        _block(
            "slow_mu_s_obs", "dataset_slow", [datasets[j].name for j in has_slow],
            latent["mu_s"][..., k[has_slow]], [datasets[j].slow_mu_s_se for j in has_slow],
            [datasets[j].slow_mu_s for j in has_slow],
        )
    ]  # fmt: skip


def wall_law_enters(spec: ModelSpec, regimes: Sequence[str]) -> bool:
    """Whether the wall law (``[priors.wall_fluidity]``) weighs any of these walls.

    It does for a wall past yield (``local``) under the ``auto`` boundary mode; ``local``
    (every wall at its local fluidity, f = 1) leaves it unused.
    """
    law = spec.priors.wall_fluidity is not None and spec.boundary.inner == "auto"
    return law and "local" in regimes


def same_model_on(datasets: Sequence[Dataset], a: ModelSpec, b: ModelSpec) -> bool:
    """Whether two specs make the same model of ``datasets``.

    True when they differ at most in name and in the inner boundary mode, and the modes
    give every dataset's inner wall the same regime (:func:`inner_wall_regimes`): the
    default ``auto`` on data whose walls all creep is ``wall_latent``, and on data whose
    walls all flow, ``wall_local``. The prior of a wall's regime (``wall_offset``) counts
    only where a wall may yield (``either``), the wall law's (``wall_fluidity``) only
    where a wall is past yield (``local``).
    """

    def regimes(spec):
        mode = spec.boundary.inner
        if mode in ("zero_flux", "fixed") or spec.rheology != "cooperative":
            return (mode,) * len(datasets)
        return tuple(w.regime for w in inner_wall_regimes(datasets, spec))

    ra, rb = regimes(a), regimes(b)
    ignore = {"name": True, "source": True, "boundary": {"inner"}}
    unused = set()
    if "either" not in ra + rb:  # the regime's prior enters no wall
        unused.add("wall_offset")
    law_a, law_b = wall_law_enters(a, ra), wall_law_enters(b, rb)
    if law_a != law_b:  # one weighs a wall past yield that the other takes local
        return False
    if not law_a:
        unused.add("wall_fluidity")
    if unused:
        ignore["priors"] = unused
    if a.model_dump(exclude=ignore) != b.model_dump(exclude=ignore):
        return False
    if a.rheology != "cooperative":
        return True
    return ra == rb
