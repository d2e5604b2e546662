"""Fitting, saving and loading results (xarray DataTree, NetCDF or Zarr)."""

from __future__ import annotations

import dataclasses
import logging
import os
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import nutpie
import pymc as pm
import pytensor
import xarray as xr
from pymc.backends.arviz import patch_nutpie_idata

from bayes_rheo._version import __version__
from bayes_rheo.inference.derived_draws import group_scale_draws, wall_regime_draws
from bayes_rheo.inference.model import build_model, initial_values
from bayes_rheo.inference.native import compile_pymc_model
from bayes_rheo.inference.progress import Phases
from bayes_rheo.inference.start import laplace_starts, optimise_start
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.results import ResultAttrs, data_hash, datasets_group
from bayes_rheo.io.spec import PARAMETERS, ModelSpec
from bayes_rheo.problem import FitProblem, resolve
from bayes_rheo.problem.observation import measurements

#: Deterministics left out of the stored posterior (recomputed on demand).
UNSTORED = ("v_model",)
#: Draws of the ``prior`` group a fit stores (mu_s, A, b per particle type, as the model
#: itself draws them): the summary's prior-sd ratios and the prior-posterior figure read it.
PRIOR_DRAWS = 2000


def exact_arithmetic():
    """Compile PyTensor graphs to numba without fast-math: the same draws from any cache.

    PyTensor's numba backend compiles with LLVM fast-math flags by default
    (``config.numba__fastmath``: reassociation, contraction, approximate functions), and
    then the machine code of a freshly compiled function is not that of the same function
    loaded from the on-disk cache: on one bundled dataset the gradient at the start point
    differs in the last bit of 2 of its 19 components, and NUTS turns that into other
    chains (other draws, the same distribution). Without fast-math both are IEEE
    arithmetic in source order and agree to the bit (``tests/test_reproducible.py``). The
    likelihood kernel, where the time goes, was compiled without fast-math already.

    Returns
    -------
    context manager
        ``pytensor.config.change_flags(numba__fastmath=False)``.
    """
    return pytensor.config.change_flags(numba__fastmath=False)


def fit(
    datasets: Sequence[Dataset],
    spec: ModelSpec,
    *,
    draws: int = 1000,
    tune: int = 400,
    chains: int = 4,
    seed: int = 0,
    progress: str | Phases = "progress",
    posterior_predictive: bool = True,
    nuts: dict | None = None,
    save_warmup: bool = False,
    until: Callable[[xr.DataTree], tuple[bool, str]] | None = None,
    check_every: int = 100,
) -> xr.DataTree:
    """Sample the posterior of the model of ``datasets`` under ``spec``.

    Phases: build the model, compile its log density (nutpie, numba), find the mode
    (L-BFGS), draw each chain's start from the Laplace approximation there, sample
    (nutpie NUTS), then the pointwise log-likelihood and the posterior predictive from
    the fused kernel in numpy (no second compilation).

    Parameters
    ----------
    datasets : sequence of Dataset
        The data.
    spec : ModelSpec
        The model spec.
    draws, tune, chains : int
        NUTS settings (nutpie).
    seed : int
        Random seed; runs with the same seed, data, spec and settings give identical
        draws, whether the compiled code comes from the cache or is compiled afresh
        (:func:`exact_arithmetic`).
    progress : {"progress", "phases", "quiet"} or Phases
        What to write on stderr: phase lines and the sampler's progress, phase lines
        only, or nothing (see :class:`bayes_rheo.inference.progress.Phases`).
    posterior_predictive : bool
        Also draw the posterior predictive of every observed variable.
    nuts : dict, optional
        Sampler options overriding the spec's ``[sampler]`` (nutpie keywords).
    save_warmup : bool
        Keep the warm-up draws and their statistics (``warmup_*`` groups).
    until : callable, optional
        Sample until ``until(draws) -> (done, line)`` says done, ``draws`` then being
        at most the number of draws per chain: the rule is checked on the first ``n``
        draws of every chain, ``n = check_every, 2 check_every, ...``, and the result
        holds the first ``n`` where it first holds (``draws`` if it never does; the
        sample stats' attrs say which). Only draws count, never the clock, so the result
        is the same on any machine (e.g. :func:`bayes_rheo.analysis.summary.enough_draws`).
    check_every : int
        Draws per chain between checks of ``until``.

    Returns
    -------
    xarray.DataTree
        Groups posterior, sample_stats, log_likelihood, posterior_predictive,
        observed_data, constant_data, prior (:func:`prior_group`); attrs carry the spec,
        the data hash, the package version and the datasets themselves (so the file is
        self-contained).
    """
    phases = progress if isinstance(progress, Phases) else Phases(progress)
    start = time.perf_counter()
    problem = resolve(datasets, spec)
    model, compiled = _compile(problem, phases)
    compiled_at = time.perf_counter()
    compiled, found, laplace = _start_at_the_mode(compiled, phases)
    sampling_from = time.perf_counter()
    dt = _sample(
        compiled, spec, phases, draws=draws, tune=tune, chains=chains, seed=seed, nuts=nuts,
        save_warmup=save_warmup, until=until, every=check_every,
    )  # fmt: skip
    sampled_at = time.perf_counter()
    patch_nutpie_idata(dt, model, sampling_time=sampled_at - sampling_from)
    ss = dt["sample_stats"]
    phases.say(
        f"sampled in {sampled_at - sampling_from:.1f} s: {int(ss['diverging'].sum())} "
        f"divergences, {float(ss['n_steps'].mean()):.0f} leapfrog steps per draw; "
        "post-processing (log-likelihood"
        + (", posterior predictive" if posterior_predictive else "")
        + ")"
    )
    add_observation_groups(dt, problem, seed=seed, posterior_predictive=posterior_predictive)
    dt["prior"] = xr.DataTree(prior_group(model, seed))
    dt["sample_stats"].attrs.update(
        {
            "compile_time_s": compiled_at - start,
            "start_logp": found["logp"],
            "start_optimiser": found["message"],
            "start_time_s": found["time_s"],
            "start_grad_max": found["grad_max"],
            "laplace_raised_eigenvalues": laplace["raised"],
            "postprocess_time_s": time.perf_counter() - sampled_at,
        }
    )
    dt["datasets"] = xr.DataTree(datasets_group(datasets))
    dt.attrs.update(_result_attrs(datasets, spec, seed, wall=time.perf_counter() - start))
    return dt


def prior_group(model: pm.Model, seed: int, draws: int = PRIOR_DRAWS) -> xr.Dataset:
    """Draw mu_s, A and b per particle type from the model's prior (the ``prior`` group).

    The model's own random variables are forward-sampled (``pm.sample_prior_predictive``
    restricted to the three parameters: no likelihood is evaluated), so the hierarchy is
    written once, in :func:`bayes_rheo.inference.model.build_model`. The stream is the
    fit's seed's own, apart from the sampler's.

    Returns
    -------
    xarray.Dataset
        Variables of :data:`~bayes_rheo.io.spec.PARAMETERS` in the model on dims
        (chain, draw, particle), one chain.
    """
    names = [name for name in PARAMETERS if name in model.named_vars]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    drawn = sample_prior(
        model, draws=draws, var_names=names, random_seed=rng, return_inferencedata=False
    )
    coords = {"chain": [0], "draw": np.arange(draws), "particle": list(model.coords["particle"])}
    return xr.Dataset(
        {name: (("chain", "draw", "particle"), drawn[name][None]) for name in names},
        coords=coords,
    )


def sample_prior(model: pm.Model, **options):
    """``pm.sample_prior_predictive`` in exact arithmetic, without its line per call.

    ``options`` go to ``pm.sample_prior_predictive``. The draws are compiled without
    numba (``FAST_COMPILE``; the kernel runs natively either way): on a machine with
    empty caches that is 7 s for the eight bundled datasets against 45 s, and the
    random streams are the same (values equal to 1e-15), where a numba build is
    worth its compile only for many more draws than a fit or a calibration asks.
    """
    options.setdefault("compile_kwargs", {"mode": "FAST_COMPILE"})
    logger = logging.getLogger("pymc")
    level = logger.level
    logger.setLevel(logging.WARNING)  # not a line naming every variable drawn
    try:
        with model, exact_arithmetic():
            return pm.sample_prior_predictive(**options)
    finally:
        logger.setLevel(level)


def compile_model(problem: FitProblem):
    """Build the model and compile it as :func:`fit` does; return ``(model, compiled)``.

    For many fits of one design with other observations (``compiled.with_data``), as
    simulation-based calibration does; sample with :func:`sample_compiled`.
    """
    return _compile(problem, Phases("quiet"))


def sample_compiled(
    compiled, spec: ModelSpec, *, draws: int, tune: int, chains: int, seed: int,
    until=None, check_every: int = 100,
):  # fmt: skip
    """Sample a compiled model as :func:`fit` does (mode, Laplace starts, NUTS); no extras.

    Returns nutpie's DataTree (posterior and sample_stats only).
    """
    quiet = Phases("quiet")
    compiled, _, _ = _start_at_the_mode(compiled, quiet)
    return _sample(
        compiled, spec, quiet, draws=draws, tune=tune, chains=chains, seed=seed, until=until,
        every=check_every,
    )  # fmt: skip


def _compile(problem: FitProblem, phases: Phases):
    """Build the PyMC model and compile its log density with nutpie (numba)."""
    spec = problem.spec
    phases.say(
        f"building the {spec.name} model: {len(problem.datasets)} dataset(s), "
        f"{len(problem.particles)} particle type(s)"
    )
    model = build_model(problem)
    if spec.nonlocal_rheology and spec.boundary.inner in ("auto", "local"):
        for wall in problem.regimes:
            phases.say(f"  inner wall of {wall.dataset}: {wall.regime}, {wall.reason}")
    phases.say("compiling the log density (numba)")
    # v_model is not stored (bayes_rheo.analysis.derived recomputes every field from the draws)
    keep = [v.name for v in model.free_RVs + model.deterministics if v.name not in UNSTORED]
    start = time.perf_counter()
    with exact_arithmetic():
        compiled = compile_pymc_model(
            model, initial_points=initial_values(problem), jitter_rvs=set(), var_names=keep
        )
    how = "loaded from the compile cache" if compiled.from_cache else "compiled and cached"
    phases.say(f"  {how} in {time.perf_counter() - start:.1f} s")
    return model, compiled


def _start_at_the_mode(compiled, phases: Phases):
    """Find the mode and make every chain start from a Laplace draw there."""
    phases.say(f"finding the posterior mode (L-BFGS, {compiled.n_dim} unconstrained parameters)")
    x_map, found = optimise_start(compiled)
    start_fn, laplace = laplace_starts(x_map, found["hessian"])
    lo, hi = laplace["precision_eigenvalues"]
    phases.say(
        f"mode found in {found['time_s']:.1f} s: log density {found['logp']:.1f}, largest "
        f"gradient {found['grad_max']:.1e}; chains start from the Laplace approximation "
        f"there (curvature {lo:.2g} to {hi:.2g})"
    )
    return dataclasses.replace(compiled, initial_point_func=start_fn), found, laplace


def _sample(
    compiled,
    spec: ModelSpec,
    phases: Phases,
    *,
    draws: int,
    tune: int,
    chains: int,
    seed: int,
    nuts: dict | None = None,
    save_warmup: bool = False,
    until: Callable[[xr.DataTree], tuple[bool, str]] | None = None,
    every: int = 100,
) -> xr.DataTree:
    """Run nutpie's NUTS with the spec's sampler settings (``nuts`` overrides them)."""
    sampler = {
        "target_accept": spec.sampler.target_accept,
        "adaptation": spec.sampler.adaptation,
        "maxdepth": spec.sampler.maxdepth,
        **(nuts or {}),
    }
    phases.say(
        f"sampling: {chains} chain(s) x ({tune} tuning + {'at most ' if until else ''}"
        f"{draws} draws), {sampler['adaptation']} mass matrix, target_accept "
        f"{sampler['target_accept']}, tree depth at most {sampler['maxdepth']}"
        + (f"; until converged, checked every {every} draws" if until else "")
    )
    callback = phases.sampler_callback(lines=until is not None)
    # nutpie runs `cores` chains at a time, each to its end: to stop every chain at the
    # same draw they must run together (the same work, time-shared)
    cores = sampler.pop("cores", chains if until else min(chains, os.cpu_count() or 1))
    options = dict(
        draws=draws,
        tune=tune,
        chains=chains,
        cores=cores,
        seed=seed,
        save_warmup=save_warmup,
        progress_bar=phases.bar and until is None,
        **({"progress_callback": callback} if callback else {}),
        **sampler,
    )
    if until is None or every >= draws:
        return with_group_scales(nutpie.sample(compiled, **options), spec, seed)

    def rule(trace):
        return until(with_group_scales(trace, spec, seed))

    return with_group_scales(_sample_until(compiled, options, rule, every, phases), spec, seed)


def with_group_scales(
    trace: xr.DataTree, spec: ModelSpec, seed: int, group: str = "posterior"
) -> xr.DataTree:
    """Add each draw's group scales and wall regimes (integrated out in the sampler).

    :func:`bayes_rheo.inference.derived_draws.group_scale_draws` and
    :func:`bayes_rheo.inference.derived_draws.wall_regime_draws`, into ``trace[group]``.
    """
    draws = trace[group].to_dataset()
    extra = group_scale_draws(draws, spec, seed) | wall_regime_draws(draws, seed)
    if extra:
        trace[group] = trace[group].assign(extra)
    return trace


def _sample_until(compiled, options, until, every, phases) -> xr.DataTree:
    """Sample until ``until`` holds on the first ``n`` draws of every chain (n = every, ...).

    The chains' progress comes from nutpie's progress callback (cheap); the trace is
    copied out only when every chain has passed the next check.
    """
    draws, tune = options["draws"], options["tune"]
    finished = [0]
    report = options.pop("progress_callback", None)

    def track(chains) -> None:
        finished[0] = min(c.finished_draws for c in chains)
        if report is not None:
            report(chains)

    run = nutpie.sample(
        compiled, blocking=False, progress_callback=track, progress_rate=200, **options
    )
    n, line = every, ""
    try:
        while n < draws:
            time.sleep(0.2)
            if finished[0] < tune + n:
                continue
            try:
                with warnings.catch_warnings():  # early on there are fewer draws than chains
                    warnings.filterwarnings("ignore", "Found chain dimension", UserWarning)
                    trace = run.inspect()
            except TimeoutError:  # the sampler's lock was busy: look again
                continue
            completed = _completed(trace)
            while n < draws and completed >= n:
                done, line = until(_first(trace, n))
                phases.say(f"  {n} draws per chain: {line}" + ("" if done else "; sampling on"))
                if done:
                    return _stopped(_first(run.abort(), n), n, "converged", line)
                n += every
        trace = run.wait()
    except BaseException:
        run.cancel()
        raise
    done, line = until(trace)
    phases.say(
        f"  {draws} draws per chain: {line}"
        + ("" if done else "; not converged at the cap (more draws, or a look at the model)")
    )
    return _stopped(trace, draws, "converged" if done else "cap", line)


def _completed(trace: xr.DataTree) -> int:
    """Draws every chain has finished (nutpie pads the others' with NaN)."""
    post = trace["posterior"]
    name = next(iter(post.data_vars))
    first = post[name].isel({d: 0 for d in post[name].dims if d not in ("chain", "draw")})
    return int(np.isfinite(first.values).sum(axis=1).min())


def _first(trace: xr.DataTree, n: int) -> xr.DataTree:
    """Return the trace cut to the first ``n`` draws of every chain (warm-up untouched)."""
    out = trace.copy()
    for group in ("posterior", "sample_stats"):
        out[group] = trace[group].isel(draw=slice(0, n))
    return out


def _stopped(trace: xr.DataTree, n: int, why: str, line: str) -> xr.DataTree:
    trace["sample_stats"].attrs.update(
        {"draws_per_chain": int(n), "sampling_stopped": why, "stopping_rule": line}
    )
    return trace


def _result_attrs(datasets: Sequence[Dataset], spec: ModelSpec, seed: int, wall: float) -> dict:
    """Return the attrs of a result: its spec, the data's hash, version, seed, wall time."""
    attrs = ResultAttrs(
        bayes_rheo_version=__version__,
        model_spec=spec.model_dump_json(),
        model_name=spec.name,
        data_hash=data_hash(datasets),
        seed=int(seed),
        wall_time_s=float(wall),
    )
    return {**attrs.model_dump(exclude_none=True), "result_id": attrs.result_id}


def add_observation_groups(
    dt: xr.DataTree,
    problem: FitProblem,
    *,
    seed: int = 0,
    posterior_predictive: bool = True,
) -> None:
    """Add the ``log_likelihood`` (and ``posterior_predictive``) groups from the draws.

    Every measurement of :func:`bayes_rheo.problem.observation.measurements` is evaluated on the
    posterior with numpy and the fused kernel (:func:`observation_groups`): the same
    expressions the model was built from, so nothing is compiled after sampling. Equal to
    ``pm.compute_log_likelihood`` and to the model's observation distributions
    (``tests/test_fit.py``).
    """
    loglik, predictive = observation_groups(
        dt["posterior"].to_dataset(), problem, seed=seed, predictive=posterior_predictive
    )
    dt["log_likelihood"] = xr.DataTree(loglik)
    if predictive is not None:
        dt["posterior_predictive"] = xr.DataTree(predictive)


def observation_groups(
    post: xr.Dataset, problem: FitProblem, *, seed: int = 0, predictive: bool = False
) -> tuple[xr.Dataset, xr.Dataset | None]:
    """Return the pointwise log-likelihood of every measurement at these draws.

    ``post`` holds draws (dims ``chain, draw``) of the model's variables; returns the
    log-likelihood group and, with ``predictive``, one posterior-predictive draw per
    draw (``None`` without).
    """
    latent = {
        name: post[name].transpose("chain", "draw", ...).to_numpy()
        for name in ("v_floor", "log_v_extra_sd", "P", "S0", "tau0", "r0", "phi0", "phi_i")
    }
    latent["mu_s"] = post["mu_s"].transpose("chain", "draw", "particle").to_numpy()
    latent["log_v_at"] = problem.posterior_log_speed(post)
    coords = {"chain": post["chain"].to_numpy(), "draw": post["draw"].to_numpy()}
    loglik, draws = {}, {}
    rng = np.random.default_rng(seed)
    for obs in measurements(problem.datasets, latent, xp=np):
        dims = ("chain", "draw", obs.dim)
        z = (obs.observed - obs.mu) / obs.sigma
        loglik[obs.name] = (dims, -0.5 * z * z - np.log(obs.sigma) - 0.5 * np.log(2 * np.pi))
        if predictive:
            noise = rng.standard_normal(np.broadcast_shapes(np.shape(obs.mu), np.shape(obs.sigma)))
            draws[obs.name] = (dims, obs.mu + obs.sigma * noise)
        coords[obs.dim] = obs.labels
    attrs = {"created_by": f"bayes_rheo {__version__} (numpy, fused kernel)"}
    return (
        xr.Dataset(loglik, coords=coords, attrs=attrs),
        xr.Dataset(draws, coords=coords, attrs=attrs) if predictive else None,
    )
