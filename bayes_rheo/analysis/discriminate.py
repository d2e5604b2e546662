"""Which run tells two rheologies apart? The expected elpd difference of candidate runs.

Two fits of the same data (this fit, model 1, and a rival, model 2: e.g. the
cooperative model and the local rheology, as ``bayes-rheo compare --refit`` makes them)
each predict a candidate run (:mod:`bayes_rheo.io.candidates`) as
:mod:`bayes_rheo.analysis.design` does: per posterior draw, the particle type's
parameters (a new shape x material's from the hierarchy), the reference cell's basal
friction, packing layer, wall fluidities, tracking floor and extra log v scale from the
same draw, and the wall stress at the operating point the cell reaches
(:func:`bayes_rheo.problem.operating.operating_point`, rate or stress controlled), each
model with its own rheology in the kernel. The run's measurements are log v at the
reference cell's rings, Gaussian about ``log sqrt(v^2 + floor^2)`` with the reference
rings' relative errors and the draw's extra scale in quadrature (the likelihood's
:func:`bayes_rheo.problem.observation.observed_log_speed`), and the inner wall stress
where the reference cell measures it (its relative error, at the candidate's P).

A model's posterior predictive of the run is the mixture of those Gaussians over its
draws. The ranking is the expected difference in the run's log predictive density
(elpd) between the two models when the data come from one of them:

    D(1 -> 2) = E_{y ~ p_1}[log p_1(y) - log p_2(y)] = KL(p_1 || p_2),

the expected log Bayes factor of the run alone for model 1 over model 2 (given what
the fitted data already say), and the reverse ``D(2 -> 1)``. Both are >= 0 and both
vanish only where the two predictives coincide. They are estimated by Monte Carlo
(:func:`elpd_differences`): ``n`` draws of each model (paired by position), data
simulated at each (a few noise replicates, the same standard normals for both models),
each datum scored by the mixture densities of the other ``n - 1`` draws of each model.
Leaving the datum's own draw out of both mixtures makes the estimate 0 in expectation
where the two predictives coincide (a mixture holding the draw the data came from
would favour its own model by up to ``log n``), and exactly 0 for two identical sets of
draws; swapping the models swaps the two directions. The se is a grouped jackknife
over the draws, so it counts the mixtures' Monte Carlo error as well as the data's. A
finite mixture covers a predictive that is broad against the measurement errors only
coarsely: both densities are then underestimated and D converges as ``n`` grows (a
bias the jackknife se does not measure: compare two ``n``); read the ranking, the sign
and the order of magnitude.

A candidate whose two differences are both within :data:`SE_MULTIPLE` se of 0 would
not tell the models apart (one se would call about one null direction in six
resolved). Candidates are ranked by the mean of the two directions (the expected log
Bayes factor for the true model, either model true with probability 1/2). A draw
whose run has no operating point (the wall stress it needs lies beyond
:data:`bayes_rheo.problem.operating.RATIO_SCAN`) is left out with its pair; a candidate
left with fewer than three pairs gets no number.

Not counted: P, the outer wall stress and phi(r), and the wall regime a
cell brought to the other operating point would show (the reached point only, as in
:mod:`bayes_rheo.analysis.design`); the run's own unknowns (basal friction, walls) are
the reference run's draws, not refitted, so a model that would absorb the run by moving
them is scored as if it could not (an upper bound on D where a wall or the basal
friction could mimic the other rheology).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from bayes_rheo.analysis.design import candidate_columns, candidate_draws
from bayes_rheo.errors import InputError
from bayes_rheo.io.candidates import Candidate
from bayes_rheo.io.results import StoredResult, is_fit_of
from bayes_rheo.problem.observation import observed_log_speed, ring_mask
from bayes_rheo.problem.operating import (
    COLUMN,
    RANKED,
    candidate_cell,
    operating_point,
    reference_cell,
    wall_speed,
)

#: Noise replicates of the data per generating draw.
REPLICATES = 4
#: Groups of draws of the jackknife se.
JACKKNIFE_GROUPS = 10
#: A difference beyond this many se of 0 tells the models apart.
SE_MULTIPLE = 2.0
#: A tracking floor of a fit without one [m/s] (log of it stays finite).
NO_FLOOR = 1e-300


@dataclass(frozen=True)
class RunPredictive:
    """One model's predictive of a candidate run, per draw: Gaussian measurements.

    Attributes
    ----------
    mean, sd : ndarray
        (n, m) the mean and sd of each measurement (log v at the rings [log(m/s)], then
        the inner wall stress [Pa] where the cell measures it).
    local : ndarray
        (n,) the draw's inner wall sits at its local fluidity.
    """

    mean: np.ndarray
    sd: np.ndarray
    local: np.ndarray

    def solved(self, rows) -> RunPredictive:
        """Return the predictive of those of draws ``rows`` whose run solved."""
        rows = np.asarray(rows)
        rows = rows[np.isfinite(self.mean[rows]).all(axis=1)]
        return RunPredictive(self.mean[rows], self.sd[rows], self.local[rows])


def run_predictive(result: StoredResult, cand: Candidate, idx) -> RunPredictive:
    """Predict candidate ``cand`` under ``result``'s model at flat draw indices ``idx``.

    The operating point and the measurements as the module docstring says; a draw whose
    run does not solve has NaN means (:meth:`RunPredictive.solved` leaves it out).
    """
    post = result.tree["posterior"]
    datasets = {ds.name: ds for ds in result.datasets}
    ref = reference_cell(post, datasets[candidate_cell(cand, datasets)], idx)
    ds = ref.ds
    names = (*RANKED, "nu") if result.spec.exponent == "free" else RANKED
    theta = candidate_draws(result.tree, post, cand, idx, names)
    U = wall_speed(cand, ds)
    op = operating_point(theta, ref, result.spec, cand.P, U, wall_ratio=cand.wall_ratio)
    n = len(idx)
    m = ring_mask(ds)
    floor = ref.draws["v_floor"] if ref.draws["v_floor"] is not None else np.full(n, NO_FLOOR)
    extra = ref.draws["log_v_extra_sd"]
    extra = extra[:, None] if extra is not None else 0.0
    with np.errstate(invalid="ignore"):  # an unsolved draw's NaN, left out below
        mean, sd = observed_log_speed(
            op.logv, floor[:, None], (ds.v_se[m] / ds.v[m])[None, :], extra
        )
    sd = np.broadcast_to(sd, mean.shape)
    if ds.tau_i is not None:
        S0 = op.params[:, COLUMN["S0"]]
        mean = np.column_stack([mean, S0])
        sd = np.column_stack([sd, np.full(n, ds.tau_i_se * cand.P / ds.P)])
    mean = np.where((op.solved & np.isfinite(mean).all(axis=1))[:, None], mean, np.nan)
    return RunPredictive(mean, sd, op.local)


def log_densities(y: np.ndarray, pred: RunPredictive) -> np.ndarray:
    """``log N(y_j; mean_t, sd_t)`` (J, n) of each row of ``y`` (J, m) at each draw of ``pred``."""
    z = (y[:, None, :] - pred.mean[None]) / pred.sd[None]
    lp = -0.5 * np.einsum("jnm,jnm->jn", z, z) - np.log(pred.sd).sum(axis=1)[None]
    return lp - 0.5 * y.shape[1] * np.log(2.0 * np.pi)


def _estimate(own: np.ndarray, other: np.ndarray, gen: np.ndarray, keep: np.ndarray) -> float:
    """Mean ``log p_own - log p_other`` over the data of the draws in ``keep``.

    ``own``/``other`` are (J, n) log densities of data row j, made at draw ``gen[j]``,
    at each draw; each mixture is over the kept draws but the one the row came from.
    """
    mask = keep[None, :] & (np.arange(keep.size)[None, :] != gen[:, None])
    a = logsumexp(np.where(mask, own, -np.inf), axis=1)
    b = logsumexp(np.where(mask, other, -np.inf), axis=1)
    return float(np.mean((a - b)[keep[gen]]))


def elpd_differences(
    p1: RunPredictive, p2: RunPredictive, eps: np.ndarray, groups: int = JACKKNIFE_GROUPS
) -> tuple[float, float, float, float]:
    """Monte Carlo ``D(1 -> 2)``, its se, ``D(2 -> 1)`` and its se [nats].

    ``p1`` and ``p2`` hold ``n`` draws each (paired by position), ``eps`` (n, K, m) the
    standard normal noise of ``K`` data replicates per draw, shared by both models. The
    data made at draw ``s`` of a model are scored by the mixtures of the other ``n - 1``
    draws of each model (the draw ``s`` of both left out), so two identical predictives
    give 0 in expectation, and two identical sets of draws give 0 exactly; swapping the
    models swaps the two directions. The se is a grouped jackknife over the draw pairs
    (``groups`` groups, dropped from generating and scoring alike): it counts the
    Monte Carlo error of the data and of the mixtures both.
    """
    n, K = eps.shape[:2]
    if n < 3:
        return (float("nan"),) * 4
    gen = np.repeat(np.arange(n), K)
    out = []
    for own, other in ((p1, p2), (p2, p1)):
        y = (own.mean[:, None, :] + own.sd[:, None, :] * eps).reshape(n * K, -1)
        L_own, L_other = log_densities(y, own), log_densities(y, other)
        full = _estimate(L_own, L_other, gen, np.ones(n, dtype=bool))
        labels = np.arange(n) % min(groups, n)
        jack = np.array([_estimate(L_own, L_other, gen, labels != g) for g in np.unique(labels)])
        G = jack.size
        out += [full, float(np.sqrt((G - 1) / G * np.sum((jack - jack.mean()) ** 2)))]
    return tuple(out)


def check_rival(result: StoredResult, rival: StoredResult) -> None:
    """Raise unless ``rival`` is a fit of the data ``result`` was fitted to.

    Raises
    ------
    InputError
        Naming the rival, and what it was fitted to.
    """
    if not is_fit_of(rival.tree, result.datasets, rival.spec):
        theirs = rival.tree.attrs.get("data_hash", "none")[:12]
        raise InputError(
            f"{rival.source}: data_hash: expected a fit of the data of {result.source} "
            f"({result.attrs.data_hash[:12]}..., datasets "
            f"{', '.join(ds.name for ds in result.datasets)}), got one of {theirs}...; fit the "
            "rival spec to the same datasets (as the comparison's refits beside a result are)"
        )


def _draws(result: StoredResult, n: int, seed: int) -> np.ndarray:
    """``n`` flat draw indices of ``result`` (all if fewer), in a seeded random order.

    Two posteriors of the same size get the same indices, so swapping the models swaps
    the two directions exactly.
    """
    post = result.tree["posterior"]
    total = post.sizes["chain"] * post.sizes["draw"]
    return np.random.default_rng(seed).choice(total, size=min(n, total), replace=False)


def model_name(result: StoredResult) -> str:
    """Return the model's name as the report labels it (the spec's name)."""
    return str(result.tree.attrs.get("model_name") or result.spec.name)


def discriminate(
    result: StoredResult,
    rival: StoredResult,
    candidates: Sequence[Candidate],
    *,
    n_draws: int = 100,
    seed: int = 0,
    replicates: int = REPLICATES,
) -> list[dict]:
    """Rank candidate runs by how well they would tell ``result``'s model from ``rival``'s.

    Parameters
    ----------
    result, rival : StoredResult
        Two fits of the same data (model 1 and model 2).
    candidates : sequence of Candidate
        From :func:`bayes_rheo.io.candidates.load_candidates`.
    n_draws : int
        Posterior draws per model: each generates data and scores the others' data.
    seed : int
        Which draws, and the noise.
    replicates : int
        Noise replicates of the data per draw.

    Returns
    -------
    list of dict
        One row per candidate, best first: ``label``, ``particle``, ``cell``, ``P``
        [Pa], ``control``, ``wall_speed`` [m/s], ``wall_speed_over_d`` [1/s], for each
        direction ``elpd_diff_<k>`` and ``se_<k>`` [nats] (``k`` = 1: data from model 1,
        ``log p_1 - log p_2``; 2: data from model 2, ``log p_2 - log p_1``),
        ``elpd_diff_mean`` (the two's mean, which ranks), ``tells_apart`` (either
        direction beyond :data:`SE_MULTIPLE` se; None where too few draws solved),
        ``local_fraction_<k>`` (draws whose inner wall yields at its local fluidity;
        None for the local rheology, which has no wall fluidity), ``draws_solved_<k>``
        (draws whose run has an operating point), ``draws_used`` (draw pairs solved
        under both models), ``verdict`` (:func:`run_verdict`'s sentence) and ``rank``.

    Raises
    ------
    InputError
        If ``rival`` is not a fit of the same data.
    """
    check_rival(result, rival)
    if n_draws < 3:
        raise InputError(f"draws: expected at least 3, got {n_draws}")
    idx = [_draws(model, n_draws, seed) for model in (result, rival)]
    n = min(i.size for i in idx)
    idx = [i[:n] for i in idx]
    datasets = {ds.name: ds for ds in result.datasets}
    cells = [candidate_cell(cand, datasets) for cand in candidates]  # every bad cell first
    rows = []
    for c, (cand, cell) in enumerate(zip(candidates, cells, strict=True)):
        preds = [run_predictive(m, cand, i) for m, i in zip((result, rival), idx, strict=True)]
        pairs = np.flatnonzero(
            np.isfinite(preds[0].mean).all(axis=1) & np.isfinite(preds[1].mean).all(axis=1)
        )
        p1, p2 = (p.solved(pairs) for p in preds)
        eps = np.random.default_rng([seed, c]).standard_normal((n, replicates, p1.mean.shape[1]))
        d1, se1, d2, se2 = elpd_differences(p1, p2, eps[pairs])
        ds = datasets[cell]
        U = wall_speed(cand, ds)
        row = candidate_columns(cand, cell, U, ds.d)
        known = [(d, se) for d, se in ((d1, se1), (d2, se2)) if np.isfinite(d)]
        for k, (d, se, p, model, pred) in enumerate(
            ((d1, se1, p1, result, preds[0]), (d2, se2, p2, rival, preds[1])), 1
        ):
            row[f"elpd_diff_{k}"] = float(d) if np.isfinite(d) else None
            row[f"se_{k}"] = float(se) if np.isfinite(se) else None
            walls = p.local.size and model.spec.rheology != "local"  # a local rheology: no wall
            row[f"local_fraction_{k}"] = float(p.local.mean()) if walls else None
            row[f"draws_solved_{k}"] = int(np.isfinite(pred.mean).all(axis=1).sum())
        row["elpd_diff_mean"] = float(np.mean([d for d, _ in known])) if known else None
        row["tells_apart"] = bool(any(d > SE_MULTIPLE * se for d, se in known)) if known else None
        row["draws_used"] = int(pairs.size)
        row["verdict"] = run_verdict(row, (model_name(result), model_name(rival)))
        rows.append(row)
    order = sorted(range(len(rows)), key=lambda k: -(rows[k]["elpd_diff_mean"] or -np.inf))
    return [rows[k] | {"rank": r + 1} for r, k in enumerate(order)]


def run_verdict(row: dict, names: Sequence[str]) -> str:
    """Return what the candidate would do: tell the models apart, or not, or no number."""
    if row["tells_apart"] is None:
        short = [
            f"{name} ({row[f'draws_solved_{k}']} draws solved)"
            for k, name in enumerate(names, 1)
            if row[f"draws_solved_{k}"] < 3
        ] or [f"both ({row['draws_used']} draws solved under both)"]
        return "too few operating points under " + " and ".join(short)
    return "tells them apart" if row["tells_apart"] else "would not tell them apart"


def format_discrimination(rows: list[dict], names: Sequence[str]) -> str:
    """Return the ranked table as text (``names``: model 1's and model 2's)."""
    a, b = names
    w = max(20, len(a) + 7, len(b) + 7)
    lines = [
        f"expected elpd difference of each candidate run between {a} (this fit) and {b} "
        "(nats): data simulated from one model's posterior predictive, scored by both "
        f"(from {a}: log p_{a} - log p_{b}; from {b}: the reverse), mean +- Monte Carlo se "
        "(jackknife over the draws); ranked by the mean of the two",
        f"{'rank':>4} {'candidate':<40} {'U/d [1/s]':>9} {'ctl':>6} {'from ' + a:>{w}} "
        f"{'from ' + b:>{w}} {'wall':>9} {'pairs':>5}  verdict",
    ]

    def cell(d, se):
        return "-" if d is None else f"{d:.3g} +- {se:.2g}"

    def pct(x):
        return "-" if x is None else f"{x:.0%}"

    for r in rows:
        wall = f"{pct(r['local_fraction_1'])}/{pct(r['local_fraction_2'])}"
        lines.append(
            f"{r['rank']:>4} {r['label'][:40]:<40} {r['wall_speed_over_d']:>9.3g} "
            f"{r['control']:>6} {cell(r['elpd_diff_1'], r['se_1']):>{w}} "
            f"{cell(r['elpd_diff_2'], r['se_2']):>{w}} {wall:>9} {r['draws_used']:>5}  "
            + r["verdict"]
        )
    lines.append(
        f"a run tells them apart where a direction lies beyond {SE_MULTIPLE:g} se of 0 (each "
        "is the expected log Bayes factor of the run for the model the data come from, a KL "
        "divergence, >= 0; 3 nats is a factor of 20); wall: share of draws whose inner wall "
        f"yields at its local fluidity ({a}/{b}); pairs: draws solved under both models (a "
        "draw whose run needs a wall stress beyond the scanned range is left out)"
    )
    return "\n".join(lines)
