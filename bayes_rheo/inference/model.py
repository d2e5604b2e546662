"""The PyMC model: a resolved problem (datasets and a model spec) in, a ``pm.Model`` out.

Levels: particle type (shares ``mu_s``, ``A``, ``b``) -> dataset (latent pressure,
stress profile, packing profile, wall fluidities, noise scales) -> rings.

Parameterisation. Sampling the raw parameters gives a posterior that is strongly
degenerate: the speed near the wall depends on how far the wall stress ratio sits
above ``mu_s`` and on the cooperative length there, so ``S0``, ``mu_s`` and ``A``
trade off. The sampler therefore sees, per dataset, the wall stress ratio relative to
yield, ``wall_ratio = S0 / (mu_s P)``, and everything else on a log scale with
standardised (non-centred) coordinates; the physical parameters are deterministic
functions of those.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pymc as pm
import pytensor.tensor as pt
from scipy.special import gammaln

from bayes_rheo.forward.params import FIXED_EXPONENT, FLOW_PARAMS, STRESS_PARAMS
from bayes_rheo.inference.ops import log_speed_batch_op
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.spec import ModelSpec, variance_prior
from bayes_rheo.problem import FitProblem, GroupDesign
from bayes_rheo.problem.observation import (
    WALL_DEPENDENT,
    measurements,
    unsampled_wall_fluidity,
)


def _lognormal(name, prior, dims=None):
    """Lognormal variable through a standard-normal coordinate ``name_z``."""
    z = pm.Normal(f"{name}_z", 0.0, 1.0, dims=dims)
    return pm.Deterministic(name, prior.median * pt.exp(prior.sigma * z), dims=dims)


def initial_values(problem: FitProblem) -> dict[str, np.ndarray]:
    """Return a starting point for the sampler taken from the measurements (not a prior).

    ``mu_s`` of each particle type from its slow runs where there are any (with a
    hierarchy: the intercept, and the centred effects by least squares), the wall
    stress ratio from the torque and pressure, the packing fraction at the wall and
    far from it from the profile; everything else at the prior median. It is where
    :func:`bayes_rheo.inference.start.optimise_start` starts looking for the posterior mode.

    Parameters
    ----------
    problem : FitProblem
        As passed to :func:`build_model`.

    Returns
    -------
    dict
        Values of free variables by name (standardised coordinates such as
        ``mu_s_z`` or ``mu_s_alpha_z``, ``wall_ratio_z``; and
        ``phi_i``, ``phi_far``, centred effects on their own scales).
    """
    datasets, spec = problem.datasets, problem.spec
    pri = spec.priors
    particles = problem.particles
    mu_s = {}
    for p in particles:
        slow = [ds.slow_mu_s for ds in datasets if ds.particle == p and ds.slow_mu_s is not None]
        mu_s[p] = float(np.mean(slow)) if slow else pri.mu_s.median
    ratio = []
    for ds in datasets:
        tau_i = (
            ds.tau_i if ds.tau_i is not None else mu_s[ds.particle] * ds.P * pri.wall_ratio.median
        )
        ratio.append(np.clip(tau_i / (mu_s[ds.particle] * ds.P), 0.8, 1.6))
    mu_s_z = np.log(np.array([mu_s[p] for p in particles]) / pri.mu_s.median) / pri.mu_s.sigma
    ratio = np.array(ratio)
    local = problem.local
    start = {}
    if (~local).any():
        z = np.log(ratio[~local] / pri.wall_ratio.median) / pri.wall_ratio.sigma
        start["wall_ratio_z"] = z
    if local.any():
        # mu_w = mu_s + b I_w with b at its prior median
        mu_s_local = np.array([mu_s[ds.particle] for ds in datasets])[local]
        I_w = np.maximum(ratio[local] - 1.0, 0.02) * mu_s_local / pri.b.median
        prior = pri.wall_inertial_number
        start["wall_inertial_number_z"] = np.log(I_w / prior.median) / prior.sigma
        if problem.wall_law:  # at its local fluidity, b at its prior median
            start["wall_b_log"] = np.full(int(local.sum()), np.log(pri.b.median))
    if all(ds.has("phi") for ds in datasets):
        lo, hi = pri.phi_i.low, pri.phi_i.high
        inner = [_phi_at_wall(ds, "inner") for ds in datasets]
        start["phi_i"] = np.clip(inner, lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo))
        start["phi_far"] = np.array([_phi_at_wall(ds, "outer") for ds in datasets])
    if spec.hierarchy.mu_s == "none":
        start["mu_s_z"] = mu_s_z
        return start
    alpha = np.mean(mu_s_z) * pri.mu_s.sigma
    structure = spec.hierarchy.mu_s
    integrated = spec.hierarchy.scales == "integrated"
    if (integrated or "mu_s" in spec.hierarchy.centred) and structure != "pooled":
        # alpha and zero-sum effects reproducing the per-type values by least squares
        # (the composition weights sum to 1, so centring the shape effects moves their
        # mean into alpha without changing any type's value)
        design = problem.design
        columns, blocks = [np.ones((len(particles), 1))], [("alpha", 1)]
        if "shape" in structure:
            columns.append(design.weights)
            blocks.append(("shape", len(design.shapes)))
        if "material" in structure:
            columns.append(np.eye(len(design.materials))[design.material])
            blocks.append(("material", len(design.materials)))
        coef = np.linalg.lstsq(np.hstack(columns), pri.mu_s.sigma * mu_s_z, rcond=None)[0]
        alpha = coef[0]
        coef = coef[1:]
        for group, n in blocks[1:]:
            effect, coef = coef[:n], coef[n:]
            alpha += effect.mean()
            if n == 1:
                continue
            if integrated:  # the standardised Student-t coordinates of the effects
                c = _effect_scale(spec, "mu_s")
                start[f"mu_s_{group}_t"] = zero_sum_basis(n).T @ (effect - effect.mean()) / c
            else:
                start[f"mu_s_{group}_effect"] = effect - effect.mean()
    start["mu_s_alpha_z"] = np.array(alpha / pri.mu_s.sigma)
    return start


def _phi_at_wall(ds: Dataset, wall: str) -> float:
    """Mean measured packing fraction of the three rings nearest a wall."""
    phi = ds.profiles["phi"].to_numpy(dtype=float)
    phi = phi[np.isfinite(phi)]
    return float(np.mean(phi[:3] if wall == "inner" else phi[-3:]))


def zero_sum_basis(n: int) -> np.ndarray:
    """Orthonormal basis of the zero-sum vectors of length ``n``, shape (n, n - 1)."""
    from scipy.linalg import helmert

    return helmert(n).T


def _effect_scale(spec: ModelSpec, name: str) -> float:
    """Scale of the effects' marginal Student-t, ``sqrt(beta / a)`` (integrated scales)."""
    a, beta = variance_prior(getattr(spec.priors.group_scale, name))
    return float(np.sqrt(beta / a))


def _particle_parameter(
    name: str, spec: ModelSpec, design: GroupDesign, *, coords=None, along=None, label=None
):
    """Return a rheology parameter per particle type, with the spec's hierarchy (log scale).

    ``log theta[k] = alpha + w[k] . e_shape + e_material[m[k]]``, the effects of each
    group summing to zero over its levels, so ``alpha`` is the mean over levels and has
    the spec's prior of the parameter. Effects free to shift against ``alpha`` would add
    two directions per parameter that only the priors bound: at the optimum of the eight
    bundled datasets they made the posterior correlation matrix's smallest eigenvalue
    3e-5. A group with one level in the data has no contrast to learn: its effect is zero.

    Integrated scales (the default): given the group scale, the n effects are
    ``sigma H u`` with ``H`` an orthonormal basis of the zero-sum vectors and ``u ~
    N(0, I_(n-1))`` (``pm.ZeroSumNormal``); with ``sigma^2 ~ InvGamma(a, beta)`` the
    scale integrates out in closed form, ``u ~ MvStudentT(2a, 0, beta / a I)``. It is
    sampled as ``c t`` (``t`` the unit Student-t ``{name}_{group}_t``, ``c = sqrt(beta /
    a)``), and :func:`bayes_rheo.inference.derived_draws.group_scale_draws` restores
    ``sigma`` after sampling. Sampled scales: ``sigma ~ HalfNormal(s)`` with the effects
    ``sigma z`` (non-centred) or drawn with scale ``sigma`` (centred, for the parameters
    in ``hierarchy.centred``).

    ``coords`` (a dict, filled in) receives the standardised coordinates by component
    (``"type"``, ``"alpha"``, ``"shape"``, ``"material"``) with their scales on the log
    scale; ``along`` shifts the parameter's own standardised coordinates by such a
    component's symbolic offset (:func:`_along_the_exponent`): the sampled coordinate is
    then ``z - offset``, drawn from the prior of ``z`` shifted by ``-offset``, so the
    prior of ``z`` and every value derived from it are those of the unshifted model.
    ``label`` names the sampled coordinates (default ``name``).
    """
    prior = getattr(spec.priors, name)
    structure = getattr(spec.hierarchy, name)
    along = along or {}
    label = label or name
    coords = {} if coords is None else coords
    if structure == "none":
        if "type" not in along:
            z = pm.Normal(f"{label}_z", 0.0, 1.0, dims="particle")
        else:
            z = pm.Normal(f"{label}_z", -along["type"], 1.0, dims="particle") + along["type"]
        coords["type"] = (z, prior.sigma)
        return pm.Deterministic(name, prior.median * pt.exp(prior.sigma * z), dims="particle")
    if "alpha" not in along:
        alpha_z = pm.Normal(f"{label}_alpha_z", 0.0, 1.0)
    else:
        alpha_z = pm.Normal(f"{label}_alpha_z", -along["alpha"], 1.0) + along["alpha"]
    coords["alpha"] = (alpha_z, prior.sigma)
    alpha = np.log(prior.median) + prior.sigma * alpha_z
    pm.Deterministic(f"{name}_population", pt.exp(alpha))  # the intercept, for new types
    log_theta = alpha + pt.zeros(design.weights.shape[0])
    scale = getattr(spec.priors.group_scale, name) if spec.priors.group_scale else None
    integrated = spec.hierarchy.scales == "integrated"
    centred = name in spec.hierarchy.centred
    effects = {}
    for group, levels in (("shape", design.shapes), ("material", design.materials)):
        if group not in structure:
            continue
        effect_label = f"{name}_{group}_effect"
        n = len(levels)
        if not integrated:
            sigma = pm.HalfNormal(f"sigma_{group}_{name}", scale)
        if n == 1:
            effects[group] = pm.Deterministic(effect_label, pt.zeros(1), dims=group)
        elif integrated:
            a, _ = variance_prior(scale)
            pm.modelcontext(None).add_coord(f"{group}_contrast", range(n - 1))
            shift = along.get(group)
            t = pm.MvStudentT(
                f"{label}_{group}_t", nu=2 * a, mu=np.zeros(n - 1) if shift is None else -shift,
                scale=np.eye(n - 1), dims=f"{group}_contrast",
            )  # fmt: skip
            t = t if shift is None else t + shift
            c = _effect_scale(spec, name)
            coords[group] = (t, c)
            effects[group] = pm.Deterministic(
                effect_label, c * pt.dot(zero_sum_basis(n), t), dims=group
            )
        elif centred:
            effects[group] = pm.ZeroSumNormal(effect_label, sigma=sigma, dims=group)
        else:
            z = pm.ZeroSumNormal(f"{label}_{group}_z", sigma=1.0, dims=group)
            effects[group] = pm.Deterministic(effect_label, sigma * z, dims=group)
    if "shape" in effects:
        log_theta = log_theta + pt.dot(design.weights, effects["shape"])
    if "material" in effects:
        log_theta = log_theta + effects["material"][design.material]
    return pm.Deterministic(name, pt.exp(log_theta), dims="particle")


#: Distance from yield ``|mu - mu_s|`` at which a free exponent's sampled coordinates
#: hold the cooperative length (:func:`_along_the_exponent`): the unyielded grains of the
#: flowing data sit 0.02-0.1 below yield over the few diameters where the speed decays.
DELTA_REF = 0.05


def _along_the_exponent(spec: ModelSpec, nu, exponent: dict) -> dict:
    """Offsets of ``A``'s standardised coordinates that follow ``nu`` along the data's ridge.

    With the exponent free, ``xi = A d |mu - mu_s|^-nu``, and the speeds fix the
    cooperative length where the grains are, a distance ``delta ~ DELTA_REF`` from
    yield: ``log A - nu log DELTA_REF``, not ``log A`` and ``nu`` apart. In the
    coordinates of ``A`` and ``nu`` that is a narrow ridge along which ``log A`` moves by
    ``nu log DELTA_REF`` with ``nu``: at the mode of ``data/flowing.toml`` with ``nu =
    0.35``, the Laplace correlation of the intercepts of ``A`` and ``nu`` is -0.98 (of
    their shape and material effects -0.96), +0.68 (+0.40, +0.65) in these coordinates
    (the ridge's own slope there is ``log 0.08``). The sampler therefore sees ``A``'s
    coordinates minus these offsets (``xi_ref_*``, :func:`_particle_parameter`): with
    ``L = log DELTA_REF``,

    - per type (``A`` not pooled, ``hierarchy.A = "none"``): ``L (nu - nu_0) / s_A``;
    - the intercept: ``L (nu_alpha - nu_0) / s_A`` (``nu_alpha`` the intercept of ``nu``);
    - an integrated group both share: ``L nu_alpha (c_nu / c_A) t_nu``, the effects of
      ``log A`` following ``L nu_alpha`` times those of ``log nu`` (to first order in
      them, ``L nu`` per type);

    ``nu_0`` the prior median of ``nu``, ``s_A`` and ``c`` the scales of the coordinates.
    Each offset depends on ``nu``'s coordinates only, so the map from the sampled
    coordinates to ``A``'s is a shift with unit Jacobian, and each sampled coordinate's
    prior is ``A``'s coordinate's shifted by the same offset: the prior, the posterior of
    ``mu_s``, ``A``, ``b``, ``nu`` and every Deterministic are those of the unshifted
    model; only the sampler's coordinates differ. ``log A - L nu`` then moves with the
    sampled ``xi_ref`` coordinates alone (to second order in the effects of ``log nu``).
    """
    L = np.log(DELTA_REF)
    nu_0 = spec.priors.nu.median
    s_A = spec.priors.A.sigma
    if spec.hierarchy.A == "none":
        return {"type": L * (nu - nu_0) / s_A}
    if "alpha" not in exponent:
        return {}
    z, s_nu = exponent["alpha"]
    nu_alpha = nu_0 * pt.exp(s_nu * z)
    along = {"alpha": L * (nu_alpha - nu_0) / s_A}
    if spec.hierarchy.scales == "integrated":
        c_A = _effect_scale(spec, "A")
        for group in ("shape", "material"):
            if group in exponent and group in spec.hierarchy.A:
                t, c_nu = exponent[group]
                along[group] = L * nu_alpha * (c_nu / c_A) * t
    return along


def kernel_log_speed(problem: FitProblem, params, rows):
    """Symbolic ``log v`` at the rings of the datasets ``rows`` from a (D, NPAR) parameter matrix.

    One :class:`bayes_rheo.inference.ops.LogSpeedBatch` call for all of them (a dataset may
    appear twice: the latent regime of a wall that may yield).
    """
    layout, offsets, r_eval = problem.kernel_inputs(rows)
    return log_speed_batch_op(params, layout, offsets, r_eval)[0]


def build_model(problem: FitProblem, *, log_speed=kernel_log_speed) -> pm.Model:
    """Build the PyMC model of one or more particle types (pooled as the spec's hierarchy says).

    Parameters
    ----------
    problem : FitProblem
        The datasets and the model spec (priors, boundary modes, resolution), resolved
        (:func:`bayes_rheo.problem.resolve`); datasets with the same ``particle`` share
        ``mu_s``, ``A``, ``b``.
    log_speed : callable
        ``log_speed(problem, params, rows)``: the likelihood's forward model, symbolic
        ``log v`` at the rings of the datasets ``rows`` from their (D, NPAR) parameters
        (default :func:`kernel_log_speed`, the fused kernel; the tests put the reference
        PyTensor graph here to check it against).

    Returns
    -------
    pymc.Model
        Observed variables ``log_v`` (dim ``ring``), ``P_obs``, ``tau_i_obs``,
        ``tau_o_obs``, ``phi_obs``, ``tau_r_obs``, ``P_r_obs``, ``slow_mu_s_obs`` where
        the data have them.
    """
    datasets, spec = problem.datasets, problem.spec
    ring_labels = problem.ring_labels
    coords = {"particle": problem.particles, "dataset": problem.names, "ring": ring_labels}
    with pm.Model(coords=coords) as model:
        pm.Data("ring_r", np.concatenate(problem.rings), dims="ring")
        design = problem.design
        if spec.hierarchy.grouped():
            model.add_coords({"shape": design.shapes, "material": design.materials})
        if spec.exponent == "free":
            rheology = {"mu_s": _particle_parameter("mu_s", spec, design)}
            exponent = {}
            rheology["nu"] = _particle_parameter("nu", spec, design, coords=exponent)
            along = _along_the_exponent(spec, rheology["nu"], exponent)
            rheology["A"] = _particle_parameter("A", spec, design, along=along, label="xi_ref")
            rheology["b"] = _particle_parameter("b", spec, design)
        else:
            rheology = {
                "mu_s": _particle_parameter("mu_s", spec, design),
                "A": _particle_parameter("A", spec, design) if spec.nonlocal_rheology else None,
                "b": _particle_parameter("b", spec, design),
                "nu": None,
            }
        k = problem.particle_index
        cell = _dataset_parameters(problem, rheology["mu_s"][k], rheology["b"][k])
        alternative = cell.pop("latent_regime", None)
        columns = {
            **cell,
            "mu_s": rheology["mu_s"][k],
            "A": rheology["A"][k] if rheology["A"] is not None else np.ones(len(datasets)),
            "b": rheology["b"][k],
            "nu": rheology["nu"][k]
            if rheology["nu"] is not None
            else np.full(len(datasets), FIXED_EXPONENT),
        }  # A is unused by the local rheology, nu where the exponent is fixed
        params = pt.stack([pt.as_tensor(columns[name]) for name in FLOW_PARAMS], axis=1)
        solved = list(range(len(datasets)))
        if alternative is not None:  # the latent regime's rows, in the same kernel call
            idx, S0_lat, g_i_lat = alternative
            alt = {name: pt.as_tensor(columns[name])[idx] for name in FLOW_PARAMS}
            alt |= {"S0": S0_lat, "g_i": g_i_lat}
            params = pt.concatenate(
                [params, pt.stack([alt[name] for name in FLOW_PARAMS], axis=1)]
            )
            solved += list(idx)
        log_v_all = log_speed(problem, params, solved)
        n_rings = len(ring_labels)
        log_v_at = log_v_all if alternative is None else log_v_all[:n_rings]
        pm.Deterministic("v_model", pt.exp(log_v_at), dims="ring")
        nuisance = _nuisance(datasets, spec)
        latent = {
            "log_v_at": log_v_at,
            "mu_s": rheology["mu_s"],
            **{key: cell[key] for key in STRESS_PARAMS},
            **nuisance,
        }
        blocks = measurements(datasets, latent, xp=pt)
        for obs in blocks:
            if obs.dim not in model.coords:
                model.add_coords({obs.dim: obs.labels})
            pm.Normal(
                obs.name,
                mu=obs.mu,
                sigma=obs.sigma,
                observed=pm.Data(obs.data_name, obs.observed, dims=obs.dim),
                dims=obs.dim,
            )
        if alternative is not None:
            idx, S0_lat, _ = alternative
            latent_alt = {
                "log_v_at": log_v_all[n_rings:],
                "mu_s": rheology["mu_s"],
                **{key: cell[key][idx] for key in ("P", "tau0", "r0")},
                "S0": S0_lat,
                **{key: value[idx] for key, value in nuisance.items()},
            }
            sub = [datasets[j] for j in idx]
            _mix_wall_regimes(sub, blocks, measurements(sub, latent_alt, xp=pt), spec)
    return model


def _normal_logp(x, mu, sigma):
    z = (x - mu) / sigma
    return -0.5 * z * z - pt.log(sigma) - 0.5 * np.log(2.0 * np.pi)


def _mix_wall_regimes(sub, local_blocks, latent_blocks, spec: ModelSpec) -> None:
    """Marginalise the regime of the walls that may yield (datasets ``sub``).

    The observed variables hold every dataset's measurements under the local regime;
    the potential ``inner_wall_regime`` turns each such dataset's wall-dependent part
    (:data:`bayes_rheo.problem.observation.WALL_DEPENDENT`) into the mixture
    ``log(pi L_local + (1 - pi) L_latent)``: it adds
    ``log(pi + (1 - pi) exp(log L_latent - log L_local))`` per wall. The posterior
    log-odds that each wall is local given the draw's parameters is kept
    (``wall_local_log_odds``), from which
    :func:`bayes_rheo.inference.derived_draws.wall_regime_draws` draws the regime.
    """
    names = [ds.name for ds in sub]
    pi = spec.priors.wall_offset.local_probability
    by_name = {obs.name: obs for obs in local_blocks}
    diff = pt.zeros(len(sub))
    for obs in latent_blocks:
        if obs.name not in WALL_DEPENDENT:
            continue
        local = by_name[obs.name]
        place = {label: i for i, label in enumerate(local.labels)}
        rows = np.array([place[label] for label in obs.labels])
        owner = np.array([names.index(label.split("/")[0]) for label in obs.labels])
        per_wall = (np.arange(len(sub))[:, None] == owner[None, :]).astype(float)
        gap = _normal_logp(obs.observed, obs.mu, obs.sigma) - _normal_logp(
            local.observed[rows], local.mu[rows], local.sigma[rows]
        )
        diff = diff + pt.dot(per_wall, gap)
    # a failed local solve is rejected by the observed variables; keep the sum finite
    diff = pt.minimum(diff, 1e30)
    log_odds = np.log(pi) - np.log1p(-pi) - diff
    pm.Deterministic("wall_local_log_odds", log_odds, dims="either_wall")
    pm.Potential("inner_wall_regime", pt.logaddexp(np.log(pi), np.log1p(-pi) + diff).sum())


def _dataset_parameters(problem: FitProblem, mu_s, b) -> dict:
    """Return each dataset's flow parameters: P, S0, tau0, r0 and the wall fluidities.

    In standardised coordinates: P about its measured value, tau0 and r0 scaled by P
    and d, a latent g_i and g_o by the wall shear rate ``U / d`` (sampled only where the
    forward model uses them). ``mu_s`` and ``b`` are each dataset's particle type's.
    The wall stress ratio ``wall_ratio = S0 / (mu_s P)`` is sampled for a latent inner
    wall; a local one (:attr:`bayes_rheo.problem.FitProblem.local`) samples its inertial number
    ``I_w`` instead, with ``mu_w = mu_s + b I_w`` and ``g_i = I_w / (mu_w T)``: the
    speed data pin ``I_w`` and the torque pins ``mu_s + b I_w``, a straight ridge in
    log coordinates where ``wall_ratio`` and ``b`` would make a curved one.
    """
    datasets, spec = problem.datasets, problem.spec
    pri = spec.priors
    P_obs = np.array([ds.P for ds in datasets])
    P = pm.Deterministic(
        "P", P_obs * pt.exp(pri.P.sigma * pm.Normal("P_z", 0, 1, dims="dataset")), dims="dataset"
    )
    local, either = problem.local, problem.either
    names = np.array(problem.names)
    walls = {
        "latent_wall": names[~local],
        "local_wall": names[local],
        "either_wall": names[either],
    }
    pm.modelcontext(None).add_coords({dim: v for dim, v in walls.items() if len(v)})
    wall_ratio = pt.zeros(len(datasets))
    if (~local).any():
        z = pm.Normal("wall_ratio_z", 0.0, 1.0, dims="latent_wall")
        ratio = pri.wall_ratio.median * pt.exp(pri.wall_ratio.sigma * z)
        wall_ratio = pt.set_subtensor(wall_ratio[np.flatnonzero(~local)], ratio)
    if local.any():
        idx = np.flatnonzero(local)
        prior = pri.wall_inertial_number
        I_w = _lognormal("wall_inertial_number", prior, dims="local_wall")
        b_wall = _wall_law(b[idx], pri.wall_fluidity) if problem.wall_law else b[idx]
        wall_ratio = pt.set_subtensor(wall_ratio[idx], 1.0 + b_wall * I_w / mu_s[idx])
    wall_ratio = pm.Deterministic("wall_ratio", wall_ratio, dims="dataset")
    out = {"P": P, "S0": pm.Deterministic("S0", wall_ratio * mu_s * P, dims="dataset")}
    if either.any():
        out["latent_regime"] = _latent_regime(datasets, spec, either, local, P, mu_s, b, I_w)
    out["tau0"] = pm.Deterministic(
        "tau0", P * pm.HalfNormal("tau0_over_P", pri.tau0_over_P.scale, dims="dataset"),
        dims="dataset",
    )  # fmt: skip
    d = np.array([ds.d for ds in datasets])
    out["r0"] = pm.Deterministic(
        "r0", d * _lognormal("r0_over_d", pri.r0_over_d, dims="dataset"), dims="dataset"
    )
    wall_rate = np.array([ds.wall_speed / ds.d for ds in datasets])
    if "g_i" in problem.sampled_walls:
        g_i = pt.zeros(len(datasets))
        if (~local).any():
            idx = np.flatnonzero(~local)
            g_lat = _lognormal("g_i_d_over_U", pri.g_i_d_over_U, dims="latent_wall")
            g_i = pt.set_subtensor(g_i[idx], wall_rate[idx] * g_lat)
        if local.any():
            idx = np.flatnonzero(local)
            T = d[idx] * pt.sqrt(np.array([datasets[k].rho for k in idx]) / P[idx])
            g_i = pt.set_subtensor(g_i[idx], I_w / (wall_ratio[idx] * mu_s[idx] * T))
        out["g_i"] = pm.Deterministic("g_i", g_i, dims="dataset")
    else:
        out["g_i"] = np.array([unsampled_wall_fluidity(ds, spec, "g_i") for ds in datasets])
    if "g_o" in problem.sampled_walls:
        out["g_o"] = pm.Deterministic(
            "g_o", wall_rate * _lognormal("g_o_d_over_U", pri.g_o_d_over_U, dims="dataset"),
            dims="dataset",
        )  # fmt: skip
    else:
        out["g_o"] = np.array([unsampled_wall_fluidity(ds, spec, "g_o") for ds in datasets])
    return out


def _wall_law_parts(s, prior):
    """Log prior density of ``s = -log f`` from each part of the wall law: local, transitional."""
    local = np.log(prior.local_probability) + _normal_logp(s, 0.0, prior.local_sd)
    a, rate = prior.shape, prior.rate
    positive = pt.maximum(s, 1e-300)
    gamma = a * np.log(rate) - gammaln(a) + (a - 1.0) * pt.log(positive) - rate * s
    slab = np.log1p(-prior.local_probability) + pt.switch(s > 0, gamma, -np.inf)
    return local, slab


def _wall_law(b, prior):
    """Return the b that puts each wall past yield at its local fluidity, ``b / f``.

    The sampled coordinate is ``wall_b_log = log(b / f)`` (what the wall's speeds and
    torque pin), its prior that of ``s = -log f`` (:class:`WallFluidityPrior`) shifted by
    ``log b`` (a unit Jacobian), so the regime moves along the ridge the data leave
    open instead of across it. Kept: ``wall_fluidity_fraction`` f and
    ``wall_local_probability``, each draw's conditional probability that the wall is
    local (the local part's share of the prior density at its f).
    """

    def logp(value, log_b):
        return pt.logaddexp(*_wall_law_parts(value - log_b, prior))

    def dist(log_b, size):
        local = pm.Bernoulli.dist(p=prior.local_probability, size=size)
        s = pt.switch(
            local,
            pm.Normal.dist(0.0, prior.local_sd, size=size),
            pm.Gamma.dist(alpha=prior.shape, beta=prior.rate, size=size),
        )
        return log_b + s

    def at_local(rv, size, log_b):
        return pt.full_like(rv, 0.0) + log_b

    log_b = pt.log(b)
    log_c = pm.CustomDist(
        "wall_b_log", log_b, dist=dist, logp=logp, support_point=at_local, dims="local_wall"
    )
    s = log_c - log_b
    pm.Deterministic("wall_fluidity_fraction", pt.exp(-s), dims="local_wall")
    local, slab = _wall_law_parts(s, prior)
    pm.Deterministic("wall_local_probability", pt.sigmoid(local - slab), dims="local_wall")
    return pt.exp(log_c)


def _latent_regime(datasets, spec, either, local, P, mu_s, b, I_w) -> tuple:
    """Return the latent regime of the walls that may yield (``either``): index, S0, g_i.

    ``mu_w = mu_s exp(delta) + b I_w`` with the wall's own inertial number ``I_w`` (the
    local regime's, ``delta = 0``) and ``delta ~ Normal(0, sd)`` (``wall_offset``):
    both regimes share ``I_w``, which the speeds next to the wall pin in either, and
    they meet at ``delta = 0``, so the sampler moves between them continuously.
    """
    idx = np.flatnonzero(either)
    at = np.searchsorted(np.flatnonzero(local), idx)  # their places among the local walls
    delta = pm.Normal("wall_offset", 0.0, spec.priors.wall_offset.sd, dims="either_wall")
    ratio = pt.exp(delta) + b[idx] * I_w[at] / mu_s[idx]
    ratio = pm.Deterministic("wall_ratio_latent", ratio, dims="either_wall")
    S0 = pm.Deterministic("S0_latent", ratio * mu_s[idx] * P[idx], dims="either_wall")
    T = np.array([datasets[k].d * np.sqrt(datasets[k].rho) for k in idx]) / pt.sqrt(P[idx])
    g_i = pm.Deterministic("g_i_latent", I_w[at] / (ratio * mu_s[idx] * T), dims="either_wall")
    return idx, S0, g_i


def _nuisance(datasets: Sequence[Dataset], spec: ModelSpec) -> dict:
    """Return the measurement model's latent values: speed floor, extra scatter, phi."""
    extra = pm.HalfNormal("log_v_extra_sd", spec.likelihood.extra_log_sd, dims="dataset")
    # centred on the tracking's own floor where the profile says it, else the smallest v_se
    floor_ref = np.array(
        [ds.tracking_floor if ds.tracking_floor else np.min(ds.v_se) for ds in datasets]
    )
    floor = pm.Deterministic(
        "v_floor",
        floor_ref
        * pt.exp(spec.likelihood.floor_log_sd * pm.Normal("v_floor_z", 0, 1, dims="dataset")),
        dims="dataset",
    )
    # phi(R_i) and phi0 are anticorrelated (their sum, the far-field packing, is what
    # the profile fixes best): sample phi_i and the far-field value instead.
    pri = spec.priors
    phi_i = pm.Uniform("phi_i", pri.phi_i.low, pri.phi_i.high, dims="dataset")
    phi_far = pm.Normal("phi_far", phi_i, pri.phi0.sigma, dims="dataset")
    phi0 = pm.Deterministic("phi0", phi_far - phi_i, dims="dataset")
    return {"v_floor": floor, "log_v_extra_sd": extra, "phi0": phi0, "phi_i": phi_i}
