"""Fitting, saving and loading results (xarray DataTree, NetCDF or Zarr)."""

from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import nutpie
import pymc as pm
import xarray as xr
from pymc.backends.arviz import patch_nutpie_idata
from scipy.optimize import minimize

from bayes_rheo import __version__
from bayes_rheo._atomic import atomic_path
from bayes_rheo.datasets import Dataset
from bayes_rheo.model import build_model, initial_values, jitter_variables
from bayes_rheo.spec import ModelSpec


def data_hash(datasets: Sequence[Dataset]) -> str:
    """Return the combined content hash of the datasets, in the order given [hex]."""
    import hashlib

    digest = hashlib.sha256()
    for ds in datasets:
        digest.update(ds.content_hash().encode())
    return digest.hexdigest()


#: Deterministics left out of the stored posterior (recomputed on demand).
UNSTORED = ("v_model",)


def optimise_start(compiled, maxiter: int = 500) -> tuple[np.ndarray, dict]:
    """Maximise the log posterior (L-BFGS, unconstrained space) from the data-based start.

    The data-based start (:func:`bayes_rheo.model.initial_values`) leaves ``A``,
    ``b`` and the per-dataset nuisance parameters at their prior medians, where the
    log-likelihood of eight datasets is ~-1.5e5: warm-up from there drifts through
    regions (large ``b``, creeping flow set by the walls alone) it takes hundreds of
    saturated trees to leave. The optimum is found in seconds with the compiled
    log-density and gradient. The group scales do not collapse at the optimum: the
    effects they scale are either pinned by the data (centred) or standardised
    (non-centred).

    Parameters
    ----------
    compiled : nutpie compiled model
        From ``nutpie.compile_pymc_model`` (no jitter).
    maxiter : int
        L-BFGS iterations (the log density stops changing by 1 well before 500).

    Returns
    -------
    x : ndarray
        The optimum, or the start if the optimiser made it worse.
    info : dict
        ``logp`` (at ``x``), ``message``, ``time_s``.
    """
    t = time.perf_counter()
    x0 = np.asarray(compiled.initial_point_func(0), dtype=float)
    logp_and_grad = _native_logp(compiled)

    def objective(x):
        logp, grad = logp_and_grad(x)
        if not np.isfinite(logp):  # a failed forward solve: far worse than anywhere else
            return 1e30, np.zeros_like(x)
        return -logp, -grad

    res = minimize(objective, x0, jac=True, method="L-BFGS-B", options={"maxiter": maxiter})
    at_start = objective(x0)[0]
    x, value = (res.x, res.fun) if res.fun < at_start else (x0, at_start)
    elapsed = time.perf_counter() - t
    return x, {"logp": -float(value), "message": str(res.message), "time_s": elapsed}


def _native_logp(compiled):
    """Log density and gradient through nutpie's compiled C function.

    ``compiled.logp_func`` would work too, but from Python it is a second numba
    compilation of the whole log density (44 s for one dataset, 265 s for eight
    when not in numba's disk cache);
    the C function nutpie samples with is already compiled.
    """
    double_p = ctypes.POINTER(ctypes.c_double)
    c_logp = compiled.compiled_logp_func.ctypes
    user_data = compiled.user_data.ctypes.data

    def logp_and_grad(x):
        x = np.ascontiguousarray(x, dtype=float)
        grad = np.empty_like(x)
        logp = np.empty(())
        code = c_logp(
            x.size, x.ctypes.data_as(double_p), grad.ctypes.data_as(double_p),
            logp.ctypes.data_as(double_p), user_data,
        )  # fmt: skip
        if code not in (0, 3, 4):  # 3, 4: non-finite gradient or density
            raise RuntimeError(f"log density failed (nutpie error code {code})")
        return float(logp), grad

    return logp_and_grad


#: Half-width of the uniform jitter of each chain's start about the optimum, on the
#: sampler's (standardised or log) scale: chains start apart, so R-hat can see a
#: chain that has not left its start.
JITTER = 0.5


def _jitter_mask(model: pm.Model, compiled) -> np.ndarray:
    names, slices, _ = compiled.shape_info
    jittered = {model.rvs_to_values[rv].name for rv in jitter_variables(model)}
    mask = np.zeros(compiled.n_dim, dtype=bool)
    for name, where in zip(names, slices, strict=True):
        mask[where] = name in jittered
    return mask


def _jittered(x: np.ndarray, mask: np.ndarray):
    def start(seed):
        rng = np.random.default_rng(seed)
        return x + mask * rng.uniform(-JITTER, JITTER, size=x.shape)

    return start


def fit(
    datasets: Sequence[Dataset],
    spec: ModelSpec,
    *,
    draws: int = 1000,
    tune: int = 1000,
    chains: int = 4,
    seed: int = 0,
    progressbar: bool = True,
    posterior_predictive: bool = True,
    nuts: dict | None = None,
) -> xr.DataTree:
    """Sample the posterior of the model of ``datasets`` under ``spec``.

    Parameters
    ----------
    datasets : sequence of Dataset
        The data.
    spec : ModelSpec
        The model spec.
    draws, tune, chains : int
        NUTS settings (nutpie).
    seed : int
        Random seed; runs with the same seed, data, spec and compiled-code cache state
        give identical draws.
    progressbar : bool
        Show nutpie's progress bar.
    posterior_predictive : bool
        Also draw the posterior predictive of every observed variable.
    nuts : dict, optional
        Sampler options overriding the spec's ``[sampler]`` (nutpie keywords).

    Returns
    -------
    xarray.DataTree
        Groups posterior, sample_stats, log_likelihood, posterior_predictive,
        observed_data, constant_data; attrs carry the spec, the data hash, the
        package version and the datasets themselves (so the file is self-contained).
    """
    model = build_model(datasets, spec)
    start = time.perf_counter()
    # v_model is a second forward solve per dataset in the compiled trace function;
    # it is not stored (bayes_rheo.derived recomputes every field from the draws).
    keep = [v.name for v in model.free_RVs + model.deterministics if v.name not in UNSTORED]
    compiled = nutpie.compile_pymc_model(
        model, initial_points=initial_values(datasets, spec), jitter_rvs=set(), var_names=keep
    )
    compiled_at = time.perf_counter()
    x_map, found = optimise_start(compiled)
    compiled = dataclasses.replace(
        compiled, initial_point_func=_jittered(x_map, _jitter_mask(model, compiled))
    )
    sampler = {
        "target_accept": spec.sampler.target_accept,
        "adaptation": spec.sampler.adaptation,
        **(nuts or {}),
    }
    sampling_from = time.perf_counter()
    dt = nutpie.sample(
        compiled,
        draws=draws,
        tune=tune,
        chains=chains,
        cores=min(chains, os.cpu_count() or 1),
        seed=seed,
        save_warmup=False,
        progress_bar=progressbar,
        **sampler,
    )
    patch_nutpie_idata(dt, model, sampling_time=time.perf_counter() - sampling_from)
    wall = time.perf_counter() - start
    with model:
        pm.compute_log_likelihood(dt, progressbar=False)
        if posterior_predictive:
            pm.sample_posterior_predictive(
                dt, extend_inferencedata=True, random_seed=seed, progressbar=False
            )
    dt["sample_stats"].attrs.update(
        {
            "compile_time_s": compiled_at - start,
            "start_logp": found["logp"],
            "start_optimiser": found["message"],
            "start_time_s": found["time_s"],
        }
    )
    dt.attrs.update(
        {
            "bayes_rheo_version": __version__,
            "model_spec": spec.model_dump_json(),
            "model_name": spec.name,
            "data_hash": data_hash(datasets),
            "datasets": json.dumps(
                {
                    ds.name: {
                        "meta.toml": (ds.path / "meta.toml").read_text(),
                        "profiles.csv": (ds.path / "profiles.csv").read_text(),
                    }
                    for ds in datasets
                }
            ),
            "seed": int(seed),
            "wall_time_s": float(wall),
        }
    )
    return dt


def save(dt: xr.DataTree, path: Path | str) -> Path:
    """Write a result atomically: NetCDF (h5netcdf), or Zarr when ``path`` ends in .zarr.

    The result is written to a temporary file beside ``path`` and renamed, so an
    interrupted run never leaves a half-written result.

    Parameters
    ----------
    dt : xarray.DataTree
        Result of :func:`fit`.
    path : path
        Target.

    Returns
    -------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".zarr":
        tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
        try:
            shutil.rmtree(tmp)
            dt.to_zarr(tmp, consolidated=False)
            if path.exists():
                shutil.rmtree(path)
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path
    with atomic_path(path, suffix=".nc") as tmp:
        dt.to_netcdf(tmp, engine="h5netcdf")
    return path


def load(path: Path | str) -> xr.DataTree:
    """Read a result written by :func:`save`.

    Parameters
    ----------
    path : path
        NetCDF file or Zarr store.

    Returns
    -------
    xarray.DataTree
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such result file")
    if path.suffix == ".zarr":
        return xr.open_datatree(path, engine="zarr", consolidated=False).load()
    try:
        with xr.open_datatree(path, engine="h5netcdf") as dt:
            return dt.load()
    except OSError as exc:
        raise ValueError(f"{path}: not a bayes_rheo result (NetCDF): {exc}") from None


def sampling_time(dt: xr.DataTree) -> float:
    """Return the sampling time [s] the sampler recorded (no compilation), else wall time."""
    attrs = dt["posterior"].attrs
    for key in ("sampling_time", "sampling_time_s"):
        if key in attrs:
            return float(np.asarray(attrs[key]))
    return float(dt.attrs.get("wall_time_s", float("nan")))
