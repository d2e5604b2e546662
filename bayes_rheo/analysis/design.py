"""Which run next? Expected information of candidate runs, from the posterior at hand.

For each candidate run (:mod:`bayes_rheo.io.candidates`) and each of a subset of
posterior draws, the run is predicted in the reference cell: the particle type's
(mu_s, A, b) from the draw (or, for a new shape x material, from the hierarchy's
prediction), the cell's basal friction, packing layer and wall fluidities from the
same draw of the reference dataset (scaled by P, d and U / d), and the wall stress
solved so that the first ring moves at the reference run's observed fraction of the
wall speed (rate control, as the simulator does it; or given, for a stress-controlled
candidate). A creeping wall keeps the reference wall's fluidity per U / d; where that
would exceed the local fluidity at the wall stress, the wall yields and sits at
g_loc(R_i) (the default model's local wall), so b enters. That law makes the first
ring slow down where a creeping wall yields, so a rate-controlled run can have two
stable operating points, a creeping and a yielded one: every one is found
(:func:`operating_points`), and the cell reaches the one continuous with the fitted
run as P and then U move to the candidate's (:func:`operating_point`); the other
regime's point is reported beside it.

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

from collections.abc import Sequence
from functools import partial

import numpy as np
import xarray as xr

from bayes_rheo.errors import OptionError
from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.params import FLOW_PARAMS
from bayes_rheo.io.candidates import Candidate, CandidateError
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.results import StoredResult
from bayes_rheo.problem.observation import (
    local_call_probability,
    regime_b_max,
    ring_mask,
    shear_rate_from_speed,
)
from bayes_rheo.problem.operating import (
    COLUMN,
    RANKED,
    Reference,
    candidate_cell,
    operating_point,
    reference_cell,
    type_draws,
    wall_speed,
)


def candidate_draws(dt, post, cand: Candidate, idx, names=RANKED) -> np.ndarray:
    """(n, 3) draws of (mu_s, A, b) of the candidate's type, a new one's predicted.

    :func:`bayes_rheo.problem.operating.type_draws` (``names`` as there: ``nu`` after
    the three for a fit with the exponent free), with the hierarchy's prediction
    (:func:`bayes_rheo.analysis.new_types.predict_new_type`) for a new shape x material.
    """
    predicted = None
    if cand.particle is None:
        from bayes_rheo.analysis.new_types import predict_new_type

        predicted = predict_new_type(dt, cand.shape, cand.material)
    return type_draws(post, cand, idx, predicted, names)


#: Fisher coordinates (log scale), the type's three first.
COORDS = (*RANKED, *(name for name in FLOW_PARAMS if name not in (*RANKED, "nu")))
#: The type's coordinates in :data:`COORDS`, and the run's own unknowns after them.
TYPE_COORDS, RUN_COORDS = slice(0, len(RANKED)), slice(len(RANKED), None)
#: Rings whose predicted speed is within this factor of the tracking floor are left out.
FLOOR_MARGIN = 3.0
#: Prior sd of log tau0 for a new run (HalfNormal on tau0 / P: broad in log).
TAU0_LOG_SD = 1.0


def _draw_index(post: xr.Dataset, n_draws: int, seed: int):
    n = post.sizes["chain"] * post.sizes["draw"]
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=min(n_draws, n), replace=False))


def sensitivities(params, local, jac) -> np.ndarray:
    """``d log v / d log u`` (n, rings, len(COORDS)) for the coordinates :data:`COORDS`.

    ``jac`` is the kernel's ``d log v / d params``. A local wall's fluidity is not a
    coordinate: ``g_i = g_loc(S0, P, mu_s, b)`` moves with them (``T ~ P^-1/2``).
    """
    P, S0, mu_s = (params[:, COLUMN[name]] for name in ("P", "S0", "mu_s"))
    dlog = jac * params[:, None, :]
    J = dlog[:, :, [COLUMN[c] for c in COORDS]]
    excess = np.where(local, mu_s / np.maximum(S0 / P - mu_s, 1e-300), 0.0)
    dg = dlog[:, :, COLUMN["g_i"]]
    i = {c: k for k, c in enumerate(COORDS)}
    for coord, slope in (("S0", excess), ("mu_s", -excess), ("P", -excess + 0.5), ("b", -1.0)):
        J[:, :, i[coord]] += np.where(local, slope, 0.0)[:, None] * dg
    J[:, :, i["g_i"]] = np.where(local[:, None], 0.0, dg)
    return J


def fisher(params, local, logv, jac, ref: Reference, spec):
    """Fisher information (n, len(COORDS), len(COORDS)) of one run's measurements in log COORDS.

    Also returns the number of rings above the tracking floor per draw.
    """
    ds = ref.ds
    n = params.shape[0]
    S0, tau0, r0 = (params[:, COLUMN[name]] for name in ("S0", "tau0", "r0"))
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
    """Probability per draw that the fit's ``auto`` rule calls the run's inner wall local.

    The rule (:func:`bayes_rheo.problem.observation.inner_wall_regimes`) reads the
    measured wall stress ratio, the slow run's mu_s and the shear rate of the two rings
    nearest the wall. Here: the predicted wall stress and speeds, and the measurement
    errors of the wall stress (the reference cell's relative error) and of the run's own
    slow run about the draw's mu_s (the reference's error), by
    :func:`bayes_rheo.problem.observation.local_call_probability`, as
    :func:`bayes_rheo.simulate.candidate_run` makes the run. Where the rule calls
    a wall local that is latent (a transitional wall) the fit takes b from the wall
    assumption: a narrower and biased b, which the prediction here does not model.
    """
    ds = ref.ds
    n = params.shape[0]
    if spec.boundary.inner != "auto":
        return np.full(n, 1.0 if spec.boundary.inner == "local" else 0.0)
    if ds.tau_i is None:
        return np.zeros(n)
    P, S0, mu_s = (params[:, COLUMN[name]] for name in ("P", "S0", "mu_s"))
    r = ds.r[ring_mask(ds)][:2]
    v = np.exp(logv[:, :2])
    gammadot = shear_rate_from_speed((v[:, 1] - v[:, 0]) / (r[1] - r[0]), v[:, 0], r[0])
    mu_w = S0 / P
    I_w = gammadot * ph.microscopic_time(ds.d, ds.rho, P)
    slow_se = ds.slow_mu_s_se or 0.02  # as the simulated run draws its slow run
    mu_w_se = mu_w * (ds.tau_i_se / ds.tau_i)
    return local_call_probability(mu_w, mu_w_se, mu_s, slow_se, I_w, regime_b_max(spec))


def _nuisance_prior_sd(spec, local: bool) -> np.ndarray:
    """Prior sd of the run's own unknowns (log scale), in their order in :data:`COORDS`."""
    pri = spec.priors
    sd = {
        "P": pri.P.sigma,
        "S0": pri.wall_ratio.sigma,
        "tau0": TAU0_LOG_SD,
        "r0": pri.r0_over_d.sigma,
        "g_i": pri.g_i_d_over_U.sigma if not local else 1.0,
        "g_o": pri.g_o_d_over_U.sigma,
    }
    return np.array([sd[name] for name in COORDS[RUN_COORDS]])


def _predicted(point, ref, spec, cov_now, t_idx):
    """Predicted posterior variances of log (mu_s, A, b) and the EIG per draw at ``point``.

    ``point`` is ``(params, local, logv, jac, solved)``; NaN at unsolved draws.
    """
    params, local, logv, jac, solved = point
    F = fisher(params, local, logv, jac, ref, spec)[0]
    prior = np.zeros((len(COORDS), len(COORDS)))
    prior[TYPE_COORDS, TYPE_COORDS] = np.linalg.inv(cov_now)
    n = params.shape[0]
    pred_var, eig = np.full((n, len(RANKED)), np.nan), np.full(n, np.nan)
    now_t = cov_now[np.ix_(t_idx, t_idx)]
    for k in np.flatnonzero(solved):
        lam = prior.copy()
        lam[RUN_COORDS, RUN_COORDS] += np.diag(_nuisance_prior_sd(spec, bool(local[k])) ** -2.0)
        cov = np.linalg.inv(lam + F[k])[TYPE_COORDS, TYPE_COORDS]
        pred_var[k] = np.diag(cov)
        new_t = cov[np.ix_(t_idx, t_idx)]
        eig[k] = 0.5 * (np.linalg.slogdet(now_t)[1] - np.linalg.slogdet(new_t)[1])
    return pred_var, eig


def _share(solved, mask):
    return float(mask[solved].mean()) if solved.any() else None


def _sd_among(solved, var, mask):
    """Return the predicted sd among the solved draws in ``mask`` (one regime), or None."""
    m = solved & mask
    return float(np.sqrt(np.mean(var[m]))) if m.any() else None


def candidate_columns(cand: Candidate, cell: str, U: float, d: float) -> dict:
    """Return the columns that name a candidate run in a ranking: label, type, cell, P, control."""
    return {
        "label": cand.label,
        "particle": cand.particle or f"{cand.material} " + "+".join(cand.shape),
        "cell": cell,
        "P": cand.P,
        "control": "rate" if cand.wall_ratio is None else "stress",
        "wall_speed": float(U),
        "wall_speed_over_d": float(U / d),
    }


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
        mu_s, A, b ``sd_now`` and ``sd_predicted`` (of log theta: the root mean of the
        draws' predicted variances, a mixture over the draws' wall regimes), ``control``
        (``rate`` or ``stress``), ``local_fraction`` (draws whose wall, at the operating
        point the cell reaches, yields at its local fluidity), ``fit_local_fraction``
        (the probability that the fit's ``auto`` rule calls it local),
        ``operating_points`` (median per draw, stable and unstable),
        ``bistable_fraction`` (draws with two stable points), ``other_regime_fraction``
        (draws with a stable point in the other wall regime: a cell that jumps there,
        by a disturbance or another history, gives the other run),
        ``sd_predicted_<target>_local`` and ``_latent`` (the predicted sd of the first
        target among the draws in each regime), ``sd_predicted_<target>_other`` (at the
        other regime's stable point, among the draws that have one: the run a cell
        brought there would give), ``rings_used`` (median rings above the
        floor), ``draws_used``, ``rank``.
    """
    bad = [t for t in target if t not in RANKED]
    if bad:
        raise CandidateError(f"target: expected some of {', '.join(RANKED)}, got {bad}")
    result = StoredResult.of(dt)
    spec = result.spec
    if spec.exponent == "free":
        raise OptionError(
            f"design: the fit ({spec.name}) has the cooperative length's exponent free; "
            "candidate runs are ranked for fits with the exponent fixed at 1/2 only"
        )
    post = dt["posterior"]
    idx = _draw_index(post, n_draws, seed) if draw_index is None else np.asarray(draw_index)
    datasets = {ds.name: ds for ds in result.datasets}
    t_idx = [RANKED.index(t) for t in target]
    rows = []
    for cand in candidates:
        theta = candidate_draws(dt, post, cand, idx)
        cell = candidate_cell(cand, datasets)
        ref = reference_cell(post, datasets[cell], idx)
        U = wall_speed(cand, ref.ds)
        op = operating_point(theta, ref, spec, cand.P, U, wall_ratio=cand.wall_ratio)
        params, local, solved = op.params, op.local, op.solved
        rings = fisher(params, local, op.logv, op.jac, ref, spec)[1]
        fit_local = fit_regime_local(params, op.logv, ref, spec)
        cov_now = np.cov(np.log(candidate_draws(dt, post, cand, None)).T)
        pred_var, eig = _predicted(
            (params, local, op.logv, op.jac, solved), ref, spec, cov_now, t_idx
        )
        if local.any():
            # a wall at its local fluidity that the fit's rule calls latent (its measured
            # stress and shear rate asking a b beyond the prior's reach) is fitted with a
            # latent fluidity of its own, b leaving it: the prediction mixes the two fits
            # by the rule's call probability
            treat = np.zeros_like(local)
            var_lat, eig_lat = _predicted(
                (params, treat, op.logv, op.jac, solved), ref, spec, cov_now, t_idx
            )
            w = np.where(local, fit_local, 0.0)
            pred_var = w[:, None] * pred_var + (1.0 - w[:, None]) * var_lat
            eig = w * eig + (1.0 - w) * eig_lat
        if op.other is not None:
            other_var = _predicted(op.other, ref, spec, cov_now, t_idx)[0][:, t_idx[0]]
            other_solved = op.other[4]
            sd_other = float(np.sqrt(np.mean(other_var[other_solved])))
        else:
            sd_other = None
        any_solved = bool(solved.any())
        share = partial(_share, solved)
        sd_in = partial(_sd_among, solved, pred_var[:, t_idx[0]])
        S0, mu_s = params[:, COLUMN["S0"]], theta[:, RANKED.index("mu_s")]

        row = {
            **candidate_columns(cand, cell, U, ref.ds.d),
            "cell_wall_speed_over_d": float(ref.ds.wall_speed / ref.ds.d),
            "eig": float(np.mean(eig[solved])) if any_solved else None,
            "local_fraction": share(local),
            "fit_local_fraction": float(fit_local[solved].mean()) if any_solved else None,
            "operating_points": float(np.median(op.points[solved])) if any_solved else None,
            "bistable_fraction": share(op.stable_points > 1),
            "other_regime_fraction": share(op.other_local),
            f"sd_predicted_{target[0]}_local": sd_in(local),
            f"sd_predicted_{target[0]}_latent": sd_in(~local),
            f"sd_predicted_{target[0]}_other": sd_other,
            "rings_used": float(np.median(rings[solved])) if any_solved else None,
            "draws_used": int(solved.sum()),
            "wall_ratio": float(np.median(S0[solved] / (mu_s[solved] * cand.P)))
            if any_solved
            else None,
            "b_max": regime_b_max(spec),
        }
        var = np.mean(pred_var[solved], axis=0) if any_solved else np.full(len(RANKED), np.nan)
        for j, p in enumerate(RANKED):
            row[f"sd_now_{p}"] = float(np.sqrt(cov_now[j, j]))
            row[f"sd_predicted_{p}"] = float(np.sqrt(var[j])) if any_solved else None
        rows.append(row)
    order = sorted(range(len(rows)), key=lambda k: -(rows[k]["eig"] or -np.inf))
    ranked = [rows[k] | {"rank": r + 1} for r, k in enumerate(order)]
    return ranked


def format_design(rows: list[dict], target: Sequence[str]) -> str:
    """Return the ranked table as text."""
    sd_head = " ".join(f"{'sd log ' + p:>15}" for p in RANKED)
    hdr = (
        f"{'rank':>4} {'candidate':<40} {'U/d [1/s]':>9} {'pts':>4} {'2 st':>5} {'wall':>5} "
        f"{'fit':>5} {'EIG':>6} {'other':>6} "
    )
    lines = [
        f"expected information about log {', '.join(target)} (nats; linear-Gaussian "
        "approximation per posterior draw), and the predicted posterior sd of each log "
        "theta (now -> after the run; a mixture over the draws' wall regimes)",
        hdr + sd_head,
    ]

    def pct(x):
        return "-" if x is None else f"{x:.0%}"

    for r in rows:
        cells = [
            f"{r[f'sd_now_{p}']:.3f}->"
            + ("  -  " if r[f"sd_predicted_{p}"] is None else f"{r[f'sd_predicted_{p}']:.3f}")
            for p in RANKED
        ]
        eig = "-" if r["eig"] is None else f"{r['eig']:.2f}"
        pts = "-" if r["operating_points"] is None else f"{r['operating_points']:g}"
        pts = "S" if r["control"] == "stress" else pts
        other = r.get(f"sd_predicted_{target[0]}_other")
        other = "-" if other is None else f"{other:.3f}"
        lines.append(
            f"{r['rank']:>4} {r['label'][:40]:<40} {r['wall_speed_over_d']:>9.3g} {pts:>4} "
            f"{pct(r['bistable_fraction']):>5} {pct(r['local_fraction']):>5} "
            f"{pct(r['fit_local_fraction']):>5} {eig:>6} {other:>6} "
            + " ".join(f"{c:>15}" for c in cells)
        )
    lines.append(
        "pts: operating points of the rate-controlled run per draw (median; S: stress "
        "controlled, one); 2 st: draws with two stable points (a creeping and a yielded "
        "wall), of which the cell reaches the one continuous with the fitted run as P and "
        "then the wall speed are moved to the candidate's; wall: share of draws whose wall, "
        "there, yields at its local fluidity (the speeds then carry b); fit: the "
        "probability that the fit's auto rule calls it local from the run's measured wall "
        f"stress, slow-run mu_s and speeds; other: the predicted sd of log {target[0]} at the "
        "other regime's stable point, where a draw has one (a cell brought there, e.g. "
        "started under stress control, gives that run). Where fit exceeds wall, the wall is "
        "transitional: a fit would take b from the wall assumption, narrower than "
        "predicted here and biased."
    )
    return "\n".join(lines)
