"""Which run next? Expected information of candidate runs, from the posterior at hand.

For each candidate run (:mod:`bayes_rheo.io.candidates`) and each of a subset of
posterior draws, the run is predicted in the reference cell: the particle type's
(mu_s, A, b) from the draw (or, for a new shape x material, from the hierarchy's
prediction), the cell's basal friction, packing layer and wall fluidities from the
same draw of the reference dataset (scaled by P, d and U / d), and the wall stress
solved so that the first ring moves at the reference run's observed fraction of the
wall speed (rate control, as the simulator does it). A creeping wall keeps the
reference wall's fluidity per U / d; where that would exceed the local fluidity at
the solved wall stress, the wall yields and sits at g_loc(R_i) (the default model's
local wall), so b enters.

The information is the linear-Gaussian (Laplace) approximation per draw: the Fisher
information ``F = J^T W J`` of the run's measurements (log v at the reference rings
above the tracking floor, the wall stresses and P the reference cell measures; W their
inverse variances) from the fused kernel's Jacobian, in log coordinates of
``(mu_s, A, b)`` and of the run's own unknowns (P, S0, tau0, r0, the wall fluidities).
The prior precision is the inverse posterior covariance of the type's log (mu_s, A, b)
(from the draws) and the model's priors for the run's unknowns, which the run must
learn itself and which are marginalised (their block is inverted with the rest). The
predicted posterior covariance is ``(Lambda_0 + F)^-1``; the expected information
gain about the target is ``1/2 log det Sigma_now,T - 1/2 log det Sigma_new,T``,
averaged over draws.

What it assumes, and where it breaks:

- The posterior of the type is close to Gaussian in log coordinates. It is not where
  a parameter is prior-dominated and bounded by what the data exclude (b in creeping
  flows: a one-sided plateau); the predicted sd is then a guide to the ranking more
  than a forecast, and the honest check (``benchmarks/design_check.py``) measures it.
- Linearity over the run's own error bars: fine for log v with 5-10% errors, not for
  rings near the tracking floor, which are left out (a ring whose predicted speed is
  within 3x of the floor carries almost no information and is non-linear).
- The measurements counted are log v, P, the wall stresses and phi(r) (which pins the
  packing layer's r0, shared with the basal friction); photoelastic profiles are not.
- The run informs only its own particle type: what it would teach the other types
  through the hierarchy's group effects is not counted (a lower bound for them).
- The wall regime and the slip are the reference run's physics carried over; a run far
  outside the fitted range (another decade of wall speed) extrapolates both.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import xarray as xr

from bayes_rheo.forward import kernel
from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.observation import (
    regime_b_max,
    ring_mask,
    shear_rate_from_speed,
    wall_b_needed,
)
from bayes_rheo.io.candidates import Candidate, CandidateError
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.results import stored_datasets
from bayes_rheo.io.spec import PARAMETERS, spec_of_result

#: Fisher coordinates (log scale), the type's three first.
COORDS = ("mu_s", "A", "b", "P", "S0", "tau0", "r0", "g_i", "g_o")
#: Rings whose predicted speed is within this factor of the tracking floor are left out.
FLOOR_MARGIN = 3.0
#: Prior sd of log tau0 for a new run (HalfNormal on tau0 / P: broad in log).
TAU0_LOG_SD = 1.0
#: Fluidity of a local wall below yield [U / d] (the reference wall was local).
LOCAL_WALL_FLOOR = 1e-6


@dataclass(frozen=True)
class Reference:
    """The cell a candidate is run in: a fitted dataset and its posterior draws."""

    ds: Dataset
    draws: dict  # per draw: tau0_over_P, r0_over_d, g_i_d_over_U (or None), g_o_d_over_U, ...
    slip: float  # observed v(first ring) / wall speed
    local_wall: bool


def _draw_index(post: xr.Dataset, n_draws: int, seed: int):
    n = post.sizes["chain"] * post.sizes["draw"]
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=min(n_draws, n), replace=False))


def flat_draws(da: xr.DataArray, idx) -> np.ndarray:
    """Return ``da`` at flat draw indices ``idx`` over (chain, draw), sample axis first."""
    return da.stack(sample=("chain", "draw")).transpose("sample", ...).values[idx]


def reference_cell(post, ds: Dataset, idx) -> Reference:
    """Return the cell of fitted dataset ``ds`` at posterior draws ``idx`` (flat indices)."""

    def per_dataset(name, dim="dataset"):
        if name not in post or ds.name not in post[name].coords[post[name].dims[-1]].values:
            return None
        da = post[name]
        return flat_draws(da.sel({da.dims[-1]: ds.name}), idx)

    local = "local_wall" in post.coords and ds.name in post.coords["local_wall"].values
    draws = {
        key: per_dataset(key)
        for key in ("tau0_over_P", "r0_over_d", "g_i_d_over_U", "g_o_d_over_U",
                    "log_v_extra_sd", "v_floor", "phi_i", "phi0")
    }  # fmt: skip
    m = ring_mask(ds)
    slip = float(ds.v[m][0] / ds.wall_speed)
    return Reference(ds, draws, slip, local)


def candidate_cell(cand: Candidate, datasets: dict[str, Dataset]) -> str:
    """Return the fitted dataset a candidate runs in the cell of (the type's first by default)."""
    cell = cand.cell or next(
        (name for name, ds in datasets.items() if ds.particle == cand.particle), None
    )
    if cell not in datasets:
        raise CandidateError(
            f"{cand.source}: candidate {cand.label!r}: cell {cell!r} is not a dataset of "
            f"the fit (datasets: {', '.join(datasets)})"
        )
    return cell


def wall_speed(cand: Candidate, ds: Dataset) -> float:
    """Return the candidate's inner-wall speed [m/s] (given in m/s or in d/s)."""
    return cand.wall_speed if cand.speed_unit == "m/s" else cand.wall_speed * ds.d


def type_draws(dt, post, cand: Candidate, idx) -> np.ndarray:
    """(n, 3) draws of (mu_s, A, b) of the candidate's type (every draw: ``idx=None``)."""
    if idx is None:
        idx = np.arange(post.sizes["chain"] * post.sizes["draw"])
    if cand.particle is not None:
        if cand.particle not in post["mu_s"].coords["particle"].values:
            known = ", ".join(map(str, post["mu_s"].coords["particle"].values))
            raise CandidateError(
                f"{cand.source}: candidate {cand.label!r}: particle {cand.particle!r} is not in "
                "the fit "
                f"(types: {known}); give shape and material for a new one"
            )
        cols = [
            flat_draws(post[p].sel(particle=cand.particle), idx)
            if p in post
            else np.ones(idx.size)
            for p in PARAMETERS
        ]
        return np.column_stack(cols)
    from bayes_rheo.analysis.compare import predict_new_type

    pred = predict_new_type(dt, cand.shape, cand.material)
    missing = [p for p in PARAMETERS if p in post and p not in pred]
    if missing:
        raise CandidateError(
            f"{cand.source}: candidate {cand.label!r}: a new shape x material needs a fit "
            f"with a hierarchy on {', '.join(missing)} (this one has none to predict from)"
        )
    cols = [flat_draws(pred[p], idx) if p in pred else np.ones(idx.size) for p in PARAMETERS]
    return np.column_stack(cols)


def _layout(ds: Dataset, spec, n: int, rings: np.ndarray):
    grid = ph.Grid.default(ds.R_i, ds.R_o, ds.d, spec.solver.cells_per_grain)
    row = kernel.layout(
        R_i=ds.R_i, R_o=ds.R_o, d=ds.d, rho=ds.rho, n=grid.n,
        inner="dirichlet", outer="dirichlet", rheology=spec.rheology,
    )  # fmt: skip
    layout = np.repeat(np.asarray(row)[None, :], n, axis=0)
    offsets = (np.arange(n + 1) * rings.size).astype(np.int64)
    return layout, offsets, np.tile(rings, n)


def operating_point(theta, ref: Reference, spec, P: float, U: float, *, iterations: int = 45):
    """Solve each draw's wall stress for a rate-controlled run at pressure P, wall speed U.

    Returns the kernel's parameter rows (n, 9), whether each wall sits at its local
    fluidity, the log v and Jacobian at the reference rings, and which draws solved.
    """
    ds = ref.ds
    n = theta.shape[0]
    rings = ds.r[ring_mask(ds)]
    layout, offsets, r_eval = _layout(ds, spec, n, rings)
    T = ph.microscopic_time(ds.d, ds.rho, P)
    mu_s, A, b = theta.T
    params = np.zeros((n, kernel.NPAR))
    params[:, 0] = P
    params[:, 2] = ref.draws["tau0_over_P"] * P
    params[:, 3] = ref.draws["r0_over_d"] * ds.d
    params[:, 4:7] = theta
    g_lat = (
        np.full(n, np.inf)
        if ref.local_wall or ref.draws["g_i_d_over_U"] is None
        else ref.draws["g_i_d_over_U"] * U / ds.d
    )
    params[:, 8] = ref.draws["g_o_d_over_U"] * U / ds.d
    target = np.log(ref.slip * U)
    # bisection on the wall stress ratio (monotone: more stress, faster first ring)
    floor = LOCAL_WALL_FLOOR * U / ds.d

    def wall(S0):
        # a wall below yield keeps its own (latent) fluidity; a local one is floored
        g_loc = ph.local_fluidity(S0 / P, mu_s=mu_s, b=b, T=T)
        local = (g_loc > 0) & (g_loc <= g_lat)
        g = np.where(local, g_loc, g_lat)
        return np.where(np.isfinite(g), g, floor), local

    lo, hi = np.full(n, 0.5), np.full(n, 4.0)
    for _ in range(iterations):
        ratio = 0.5 * (lo + hi)
        params[:, 1] = ratio * mu_s * P
        params[:, 7] = wall(params[:, 1])[0]
        logv, _ = kernel.log_speed_batch(params, layout, offsets, r_eval)
        first = logv[offsets[:-1]]
        fast = ~np.isfinite(first) | (first > target)
        hi = np.where(fast, ratio, hi)
        lo = np.where(fast, lo, ratio)
    params[:, 1] = 0.5 * (lo + hi) * mu_s * P
    params[:, 7], local = wall(params[:, 1])
    logv, jac = kernel.log_speed_batch(params, layout, offsets, r_eval)
    logv = logv.reshape(n, rings.size)
    jac = jac.reshape(n, rings.size, kernel.NPAR)
    first = logv[:, 0]
    solved = np.isfinite(logv).all(axis=1) & (np.abs(first - target) < 1e-3) & (params[:, 7] > 0)
    return params, local, logv, jac, solved


def sensitivities(params, local, jac) -> np.ndarray:
    """``d log v / d log u`` (n, rings, 9) for the coordinates :data:`COORDS`.

    ``jac`` is the kernel's ``d log v / d params``. A local wall's fluidity is not a
    coordinate: ``g_i = g_loc(S0, P, mu_s, b)`` moves with them (``T ~ P^-1/2``).
    """
    P, S0, mu_s = params[:, 0], params[:, 1], params[:, 4]
    dlog = jac * params[:, None, :]
    J = dlog[:, :, [kernel.PARAMS.index(c) for c in COORDS]]
    excess = np.where(local, mu_s / np.maximum(S0 / P - mu_s, 1e-300), 0.0)
    dg = dlog[:, :, kernel.PARAMS.index("g_i")]
    i = {c: k for k, c in enumerate(COORDS)}
    for coord, slope in (("S0", excess), ("mu_s", -excess), ("P", -excess + 0.5), ("b", -1.0)):
        J[:, :, i[coord]] += np.where(local, slope, 0.0)[:, None] * dg
    J[:, :, i["g_i"]] = np.where(local[:, None], 0.0, dg)
    return J


def fisher(params, local, logv, jac, ref: Reference, spec):
    """Fisher information (n, 9, 9) of one run's measurements in log :data:`COORDS`.

    Also returns the number of rings above the tracking floor per draw.
    """
    ds = ref.ds
    n = params.shape[0]
    S0, tau0, r0 = params[:, 1], params[:, 2], params[:, 3]
    J = sensitivities(params, local, jac)
    i = {c: k for k, c in enumerate(COORDS)}
    m = ring_mask(ds)
    rel = ds.v_se[m] / ds.v[m]
    extra = ref.draws["log_v_extra_sd"]
    var = rel[None, :] ** 2 + (extra[:, None] ** 2 if extra is not None else 0.0)
    floor = ref.draws["v_floor"] if ref.draws["v_floor"] is not None else np.full(n, 0.0)
    above = np.exp(logv) > FLOOR_MARGIN * floor[:, None]
    w = np.where(above, 1.0 / var, 0.0)
    F = np.einsum("nri,nr,nrj->nij", J, w, J)
    rows = [(np.eye(len(COORDS))[i["P"]][None, :].repeat(n, 0), ds.P_se / ds.P)]
    if ds.tau_i is not None:
        rows.append((np.eye(len(COORDS))[i["S0"]][None, :].repeat(n, 0), ds.tau_i_se / ds.tau_i))
    if ds.tau_o is not None:
        gap = ds.R_o - ds.R_i
        decay = np.exp(-gap / r0)
        tau_o = S0 * (ds.R_i / ds.R_o) ** 2 + tau0 * (1.0 - decay)
        row = np.zeros((n, len(COORDS)))
        row[:, i["S0"]] = S0 * (ds.R_i / ds.R_o) ** 2 / tau_o
        row[:, i["tau0"]] = tau0 * (1.0 - decay) / tau_o
        row[:, i["r0"]] = -tau0 * decay * gap / r0 / tau_o
        rows.append((row, ds.tau_o_se / ds.tau_o))
    for row, sd in rows:
        F += np.einsum("ni,nj->nij", row, row) / sd**2
    F[:, i["r0"], i["r0"]] += _packing_information(ds, ref, r0)
    return F, above.sum(axis=1)


def _packing_information(ds: Dataset, ref: Reference, r0) -> np.ndarray:
    """Information on log r0 from the run's phi(r) profile (Eq. 8), per draw.

    ``phi = phi_i + phi0 (1 - exp(-(r - R_i) / r0))``: phi_i and phi0 are the run's own
    unknowns (flat priors here), marginalised by the Schur complement. Zero where the
    cell does not measure phi.
    """
    if not ds.has("phi") or ref.draws.get("phi0") is None:
        return np.zeros_like(r0)
    se = ds.profiles["phi_se"].to_numpy(dtype=float)
    keep = np.isfinite(ds.profiles["phi"].to_numpy(dtype=float)) & (se > 0)
    x = (ds.r[keep] - ds.R_i)[None, :] / r0[:, None]
    decay = np.exp(-x)
    # d phi / d (log r0, phi_i, phi0)
    J = np.stack([-ref.draws["phi0"][:, None] * decay * x, np.ones_like(x), 1.0 - decay], axis=-1)
    w = 1.0 / se[keep] ** 2
    F = np.einsum("nri,r,nrj->nij", J, w, J)
    return F[:, 0, 0] - np.einsum(
        "ni,nij,nj->n", F[:, 0, 1:], np.linalg.inv(F[:, 1:, 1:]), F[:, 1:, 0]
    )


def fit_regime_local(params, logv, ref: Reference, spec) -> np.ndarray:
    """Whether the fit's ``auto`` rule would call the run's inner wall local, per draw.

    :func:`bayes_rheo.forward.observation.inner_wall_regimes` on the predicted speeds:
    ``b_needed = (mu_w - mu_s) / I_w`` from the two rings nearest the wall. Where this
    says local but the run's wall is latent (its fluidity below the local one, a
    transitional wall), the fit would take b from the wall assumption: a narrower and
    biased b (BENCHMARKS.md), which the prediction here does not model.
    """
    ds = ref.ds
    if spec.boundary.inner != "auto":
        return np.full(params.shape[0], spec.boundary.inner == "local")
    P, S0, mu_s = params[:, 0], params[:, 1], params[:, 4]
    r = ds.r[ring_mask(ds)][:2]
    v = np.exp(logv[:, :2])
    gammadot = shear_rate_from_speed((v[:, 1] - v[:, 0]) / (r[1] - r[0]), v[:, 0], r[0])
    mu_w = S0 / P
    I_w = gammadot * ph.microscopic_time(ds.d, ds.rho, P)
    b_needed = wall_b_needed(mu_w, mu_s, I_w)
    return (b_needed > 0) & (b_needed <= regime_b_max(spec))


def _nuisance_prior_sd(spec, local: bool) -> np.ndarray:
    pri = spec.priors
    return np.array(
        [
            pri.P.sigma,
            pri.wall_ratio.sigma,
            TAU0_LOG_SD,
            pri.r0_over_d.sigma,
            pri.g_i_d_over_U.sigma if not local else 1.0,
            pri.g_o_d_over_U.sigma,
        ]
    )


def design(
    dt: xr.DataTree,
    candidates: Sequence[Candidate],
    *,
    target: Sequence[str] = ("b",),
    n_draws: int = 100,
    seed: int = 0,
    draw_index: Sequence[int] | None = None,
) -> list[dict]:
    """Rank candidate runs by the expected information they give about ``target``.

    Parameters
    ----------
    dt : DataTree
        A fit (``bayes-rheo fit``): it carries its datasets and spec.
    candidates : sequence of Candidate
        From :func:`bayes_rheo.io.candidates.load_candidates`.
    target : sequence of str
        Parameters of the candidate's type whose information is ranked (log scale).
    n_draws : int
        Posterior draws the prediction is averaged over.
    seed : int
        Which draws.
    draw_index : sequence of int, optional
        These draws instead (flat indices over chains and draws): the prediction for
        a run simulated from one draw, as the honest check compares.

    Returns
    -------
    list of dict
        One row per candidate, best first: ``label``, ``particle``, ``cell``, ``P``,
        ``wall_speed`` [m/s], ``wall_speed_over_d`` [1/s], ``eig`` [nats], for each of
        mu_s, A, b ``sd_now`` and ``sd_predicted`` (of log theta), ``local_fraction``
        (draws whose wall yields at its local fluidity), ``rings_used`` (median rings
        above the floor), ``draws_used``, ``rank``.
    """
    bad = [t for t in target if t not in PARAMETERS]
    if bad:
        raise CandidateError(f"target: expected some of {', '.join(PARAMETERS)}, got {bad}")
    spec = spec_of_result(dt.attrs)
    post = dt["posterior"]
    idx = _draw_index(post, n_draws, seed) if draw_index is None else np.asarray(draw_index)
    with tempfile.TemporaryDirectory() as tmp:
        datasets = {ds.name: ds for ds in stored_datasets(dt, tmp)}
    t_idx = [PARAMETERS.index(t) for t in target]
    rows = []
    for cand in candidates:
        theta = type_draws(dt, post, cand, idx)
        cell = candidate_cell(cand, datasets)
        ref = reference_cell(post, datasets[cell], idx)
        U = wall_speed(cand, ref.ds)
        params, local, logv, jac, solved = operating_point(theta, ref, spec, cand.P, U)
        F, rings = fisher(params, local, logv, jac, ref, spec)
        fit_local = fit_regime_local(params, logv, ref, spec)
        cov_now = np.cov(np.log(type_draws(dt, post, cand, None)).T)
        prior = np.zeros((len(COORDS), len(COORDS)))
        prior[:3, :3] = np.linalg.inv(cov_now)
        pred_var, eig = [], []
        for k in np.flatnonzero(solved):
            lam = prior.copy()
            lam[3:, 3:] += np.diag(_nuisance_prior_sd(spec, bool(local[k])) ** -2.0)
            cov = np.linalg.inv(lam + F[k])[:3, :3]
            pred_var.append(np.diag(cov))
            now_t = cov_now[np.ix_(t_idx, t_idx)]
            new_t = cov[np.ix_(t_idx, t_idx)]
            eig.append(0.5 * (np.linalg.slogdet(now_t)[1] - np.linalg.slogdet(new_t)[1]))
        row = {
            "label": cand.label,
            "particle": cand.particle or f"{cand.material} " + "+".join(cand.shape),
            "cell": cell,
            "P": cand.P,
            "wall_speed": float(U),
            "wall_speed_over_d": float(U / ref.ds.d),
            "cell_wall_speed_over_d": float(ref.ds.wall_speed / ref.ds.d),
            "eig": float(np.mean(eig)) if eig else None,
            "local_fraction": float(local[solved].mean()) if solved.any() else None,
            "fit_local_fraction": float(fit_local[solved].mean()) if solved.any() else None,
            "rings_used": float(np.median(rings[solved])) if solved.any() else None,
            "draws_used": int(solved.sum()),
            "wall_ratio": float(np.median(params[solved, 1] / (theta[solved, 0] * cand.P)))
            if solved.any()
            else None,
            "b_max": regime_b_max(spec),
        }
        var = np.mean(pred_var, axis=0) if pred_var else np.full(3, np.nan)
        for j, p in enumerate(PARAMETERS):
            row[f"sd_now_{p}"] = float(np.sqrt(cov_now[j, j]))
            row[f"sd_predicted_{p}"] = float(np.sqrt(var[j])) if pred_var else None
        rows.append(row)
    order = sorted(range(len(rows)), key=lambda k: -(rows[k]["eig"] or -np.inf))
    ranked = [rows[k] | {"rank": r + 1} for r, k in enumerate(order)]
    return ranked


def format_design(rows: list[dict], target: Sequence[str]) -> str:
    """Return the ranked table as text."""
    sd_head = " ".join(f"{'sd log ' + p:>15}" for p in PARAMETERS)
    hdr = f"{'rank':>4} {'candidate':<40} {'U/d [1/s]':>9} {'wall':>5} {'fit':>5} {'EIG':>6} "
    lines = [
        f"expected information about log {', '.join(target)} (nats; linear-Gaussian "
        "approximation per posterior draw), and the predicted posterior sd of each log "
        "theta (now -> after the run)",
        hdr + sd_head,
    ]

    def pct(x):
        return "-" if x is None else f"{x:.0%}"

    for r in rows:
        cells = [
            f"{r[f'sd_now_{p}']:.3f}->"
            + ("  -  " if r[f"sd_predicted_{p}"] is None else f"{r[f'sd_predicted_{p}']:.3f}")
            for p in PARAMETERS
        ]
        eig = "-" if r["eig"] is None else f"{r['eig']:.2f}"
        lines.append(
            f"{r['rank']:>4} {r['label'][:40]:<40} {r['wall_speed_over_d']:>9.3g} "
            f"{pct(r['local_fraction']):>5} {pct(r['fit_local_fraction']):>5} {eig:>6} "
            + " ".join(f"{c:>15}" for c in cells)
        )
    lines.append(
        "wall: share of draws whose inner wall yields at its local fluidity (there the "
        "speeds carry b); fit: share the default fit's auto rule would call local from the "
        "run's speeds. Where fit exceeds wall, the wall is transitional (its fluidity below "
        "the local one, but within the rule's reach): a fit would take b from the wall "
        "assumption, narrower than predicted here and biased."
    )
    return "\n".join(lines)
