"""A run's operating point in a fitted cell, and the law of its inner wall.

What a new run in the cell of a fitted dataset would do, per posterior draw: the cell's
basal friction, packing layer and wall fluidities from the reference dataset's draws
(scaled by P, d and U / d, :func:`reference_cell`), the particle type's (mu_s, A, b),
and the wall stress solved so that the first ring moves at the reference run's
observed fraction of the wall speed (rate control; or given, stress control). The wall
follows one law (:func:`inner_wall_fluidity`): a creeping wall keeps the reference
wall's fluidity per U / d; where that would exceed the local fluidity at the wall
stress, the wall yields and sits at g_loc(R_i), so b enters. That makes the first ring
slow down where a creeping wall yields, so a rate-controlled run can have two stable
operating points, a creeping and a yielded one: every one is found
(:func:`operating_points`), and the cell reaches the one continuous with the fitted run
as P and then U move to the candidate's (:func:`operating_point`).

The design (:mod:`bayes_rheo.analysis.design`) predicts a candidate run's information
there, and the simulator (:func:`bayes_rheo.simulate.candidate_run`) makes the same
run real, both from here. Numpy and the fused kernel only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xarray as xr

from bayes_rheo.forward import kernel
from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.params import FIXED_EXPONENT, FLOW_PARAMS
from bayes_rheo.io.candidates import Candidate, CandidateError
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.problem.observation import ring_mask

#: Column of each flow parameter in a kernel parameter matrix (``params[:, COLUMN["S0"]]``),
#: in the order of :class:`bayes_rheo.forward.params.FlowParams`.
COLUMN = {name: i for i, name in enumerate(FLOW_PARAMS)}
#: Fluidity of a local wall below yield [U / d] (the reference wall was local).
LOCAL_WALL_FLOOR = 1e-6
#: Wall stress ratios S0 / (mu_s P) searched for a rate-controlled run's operating points.
RATIO_SCAN = np.geomspace(0.05, 6.0, 48)
#: Bisection steps per operating point (each halves a scan interval on a log scale).
BISECTIONS = 24
#: |log v(first ring) - log(slip U)| of an operating point.
ROOT_TOLERANCE = 1e-3
#: Continuation from the reference run: at most this factor in P or U per step.
CONTINUATION_STEP = 2.0


@dataclass(frozen=True)
class Reference:
    """The cell a candidate is run in: a fitted dataset and its posterior draws."""

    ds: Dataset
    draws: dict  # per draw: tau0_over_P, r0_over_d, g_i_d_over_U (or None), g_o_d_over_U, ...
    slip: float  # observed v(first ring) / wall speed
    local_wall: np.ndarray | bool  # per draw: the reference wall at its local fluidity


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
    if "wall_local" in post and ds.name in post["wall_local"].coords["either_wall"].values:
        # a wall that may yield: each draw's regime (drawn after sampling)
        local = flat_draws(post["wall_local"].sel(either_wall=ds.name), idx).astype(bool)
    draws = {
        key: per_dataset(key)
        for key in ("tau0_over_P", "r0_over_d", "g_i_d_over_U", "g_o_d_over_U",
                    "log_v_extra_sd", "v_floor", "phi_i", "phi0", "S0")
    }  # fmt: skip
    if draws["g_i_d_over_U"] is None and "g_i" in post:  # a latent draw of such a wall
        draws["g_i_d_over_U"] = per_dataset("g_i") / (ds.wall_speed / ds.d)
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
    """Return the candidate's inner-wall speed [m/s] (m/s or d/s; none given: the cell's)."""
    if cand.wall_speed is None:
        return ds.wall_speed
    return cand.wall_speed if cand.speed_unit == "m/s" else cand.wall_speed * ds.d


#: The particle type's parameters a run is made of (:func:`type_draws`) and a candidate
#: is ranked on (a fit with the cooperative length's exponent free is not ranked:
#: :func:`bayes_rheo.analysis.design.design` says so).
RANKED = ("mu_s", "A", "b")


def type_draws(post, cand: Candidate, idx, predicted=None, names=RANKED) -> np.ndarray:
    """(n, 3) draws of (mu_s, A, b) of the candidate's type (every draw: ``idx=None``).

    A type of the fit: its posterior draws. A new shape x material: ``predicted``, the
    hierarchy's draws for it (:func:`bayes_rheo.analysis.new_types.predict_new_type`).
    ``names`` is ``RANKED`` and, for a fit with the cooperative length's exponent free,
    ``nu`` after them (a fourth column, which :func:`run_inputs` reads).
    """
    if idx is None:
        idx = np.arange(post.sizes["chain"] * post.sizes["draw"])
    if cand.particle is None:
        missing = [p for p in names if p in post and p not in predicted]
        if missing:
            raise CandidateError(
                f"{cand.source}: candidate {cand.label!r}: a new shape x material needs a fit "
                f"with a hierarchy on {', '.join(missing)} (this one has none to predict from)"
            )
        return np.column_stack(
            [flat_draws(predicted[p], idx) if p in predicted else np.ones(idx.size) for p in names]
        )
    if cand.particle not in post["mu_s"].coords["particle"].values:
        known = ", ".join(map(str, post["mu_s"].coords["particle"].values))
        raise CandidateError(
            f"{cand.source}: candidate {cand.label!r}: particle {cand.particle!r} is not in "
            f"the fit (types: {known}); give shape and material for a new one"
        )
    cols = [
        flat_draws(post[p].sel(particle=cand.particle), idx) if p in post else np.ones(idx.size)
        for p in names
    ]
    return np.column_stack(cols)


def run_layout(ds: Dataset, spec, n: int, rings: np.ndarray):
    """Kernel layout, offsets and evaluation radii of ``n`` runs of cell ``ds`` at ``rings``."""
    grid = Grid.default(ds.R_i, ds.R_o, ds.d, spec.solver.cells_per_grain)
    row = kernel.layout(
        R_i=ds.R_i, R_o=ds.R_o, d=ds.d, rho=ds.rho, n=grid.n,
        inner="dirichlet", outer="dirichlet", rheology=spec.rheology, exponent=spec.exponent,
    )  # fmt: skip
    layout = np.repeat(np.asarray(row)[None, :], n, axis=0)
    offsets = (np.arange(n + 1) * rings.size).astype(np.int64)
    return kernel.constant_inputs(layout, offsets, np.tile(rings, n))


@dataclass(frozen=True)
class RunInputs:
    """A candidate run's kernel inputs per draw, its wall stress still to be found."""

    params: np.ndarray  # (n, NPAR): S0 and g_i are set per wall stress
    g_lat: np.ndarray  # the latent wall fluidity per draw [1/s]; inf where the wall is local
    T: float  # microscopic time at P [s]
    floor: float  # fluidity of a local wall below yield [1/s]
    target: float  # log of the first ring's imposed speed


def run_inputs(theta, ref: Reference, P: float, U: float) -> RunInputs:
    """Kernel inputs of a run at P and U per draw of ``theta = (mu_s, A, b)`` in ``ref``'s cell.

    A fourth column of ``theta`` is the cooperative length's exponent ``nu`` (a fit with
    it free); without it ``nu = 1/2``. A fit without an outer-wall fluidity (the local
    rheology, whose kernel does not read the walls) gets a placeholder of ``U / d``.
    """
    ds = ref.ds
    n = theta.shape[0]
    params = np.zeros((n, kernel.NPAR))
    params[:, COLUMN["P"]] = P
    params[:, COLUMN["tau0"]] = ref.draws["tau0_over_P"] * P
    params[:, COLUMN["r0"]] = ref.draws["r0_over_d"] * ds.d
    params[:, [COLUMN[name] for name in RANKED]] = theta[:, : len(RANKED)]
    free = theta.shape[1] > len(RANKED)
    params[:, COLUMN["nu"]] = theta[:, len(RANKED)] if free else FIXED_EXPONENT
    g_o = ref.draws["g_o_d_over_U"]
    params[:, COLUMN["g_o"]] = (1.0 if g_o is None else g_o) * U / ds.d
    g_lat = (
        np.full(n, np.inf)
        if ref.draws["g_i_d_over_U"] is None
        else ref.draws["g_i_d_over_U"] * U / ds.d
    )
    g_lat = np.where(ref.local_wall, np.inf, g_lat)
    T = float(ph.microscopic_time(ds.d, ds.rho, P))
    return RunInputs(params, g_lat, T, LOCAL_WALL_FLOOR * U / ds.d, float(np.log(ref.slip * U)))


def inner_wall_fluidity(mu_w, mu_s, b, T, g_lat, fraction=1.0):
    """Return the inner wall's fluidity at wall stress ratio ``mu_w``, and where it yields.

    The law of the inner wall: below yield (``mu_w <= mu_s``) the wall keeps its own,
    latent fluidity ``g_lat``; past yield it sits at ``fraction`` of its local fluidity,
    ``f g_loc(mu_w)`` (``f = 1``: a local wall, as the default fit's local wall; ``f <
    1``: a transitional wall, as the wall law's), where that is below ``g_lat``, else at
    ``g_lat`` (a wall whose latent fluidity is lower than its local one stays latent).
    ``g_lat = inf`` is a wall that is local wherever it yields. The fit's model states
    the same law symbolically (:mod:`bayes_rheo.inference.model`: ``g_i = f g_loc`` with
    ``mu_w = mu_s + (b / f) I_w``).

    Returns
    -------
    (g, local) : ndarrays
        The fluidity [1/s] (``g_lat`` or 0 below yield) and where the wall sits at
        ``f g_loc``.
    """
    g_loc = fraction * ph.local_fluidity(mu_w, mu_s=mu_s, b=b, T=T)
    local = (g_loc > 0) & (g_loc <= g_lat)
    return np.where(local, g_loc, g_lat), local


def wall_at(run: RunInputs, rows, ratio, *, local_only: bool = False):
    """Kernel rows of draws ``rows`` at wall stress ratios ``ratio``, and whether each is local.

    The wall law: a wall below yield keeps its latent fluidity; above yield it sits at
    its local fluidity g_loc(R_i) where that is below the latent one (the wall yields and
    the grains at it shear as the local rheology asks), else at the latent one. A wall
    whose reference was local sits at g_loc, floored below yield.
    """
    p = run.params[rows].copy()
    P, mu_s, b = (p[:, COLUMN[name]] for name in ("P", "mu_s", "b"))  # views of p
    p[:, COLUMN["S0"]] = ratio * mu_s * P
    g_lat = np.inf if local_only else run.g_lat[rows]
    g, local = inner_wall_fluidity(p[:, COLUMN["S0"]] / P, mu_s, b, run.T, g_lat)
    p[:, COLUMN["g_i"]] = np.where(np.isfinite(g) & (g > 0), g, run.floor)
    return p, local


def first_ring_misfit(run: RunInputs, ref: Reference, spec, rows, ratio):
    """``log v(first ring) - log(slip U)`` of draws ``rows`` at wall stress ratios ``ratio``."""
    ds = ref.ds
    p, _ = wall_at(run, rows, ratio)
    first = ds.r[ring_mask(ds)][:1]
    layout, offsets, r_eval = run_layout(ds, spec, len(rows), first)
    logv, _ = kernel.log_speed_batch(p, layout, offsets, r_eval)
    return logv - run.target


@dataclass(frozen=True)
class OperatingPoints:
    """Every operating point of a rate-controlled run, per draw (NaN-padded columns).

    ``ratio`` is the wall stress ratio ``S0 / (mu_s P)`` where the first ring moves at
    the imposed speed; ``stable`` where the first ring speeds up with the wall stress
    (a driven wall settles there; where it slows down, a small excess of stress runs
    away); ``local`` where the wall sits at its local fluidity.
    """

    ratio: np.ndarray
    stable: np.ndarray
    local: np.ndarray

    @property
    def count(self) -> np.ndarray:
        """Operating points per draw."""
        return np.isfinite(self.ratio).sum(axis=1)


def operating_points(
    run: RunInputs, ref: Reference, spec, *, refine: bool = True
) -> OperatingPoints:
    """All operating points on :data:`RATIO_SCAN` (every sign change, then bisection).

    The speed condition is not monotone in the wall stress where a creeping wall yields
    (its fluidity drops from the latent value to g_loc ~ 0 at yield and the first ring
    slows down): there are then two stable points, a creeping and a yielded one, and an
    unstable one between. A sign change across that drop is not an operating point and is
    dropped (the misfit does not vanish there). Without ``refine`` only the stable points'
    scan intervals are returned (their geometric midpoints), for the continuation.
    """
    n = run.params.shape[0]
    grid = RATIO_SCAN
    K = grid.size
    rows = np.repeat(np.arange(n), K)
    f = first_ring_misfit(run, ref, spec, rows, np.tile(grid, n)).reshape(n, K)
    known = ~np.isnan(f)
    pos = f > 0
    change = known[:, 1:] & known[:, :-1] & (pos[:, 1:] != pos[:, :-1])
    draw, k = np.nonzero(change)
    rising = ~pos[draw, k]
    if not refine:
        draw, k, rising = draw[rising], k[rising], rising[rising]
    lo, hi = grid[k], grid[k + 1]
    if refine and draw.size:
        for _ in range(BISECTIONS):
            mid = np.sqrt(lo * hi)
            fast = first_ring_misfit(run, ref, spec, draw, mid) > 0
            go_down = fast == rising  # the root lies below mid
            hi = np.where(go_down, mid, hi)
            lo = np.where(go_down, lo, mid)
    root = np.sqrt(lo * hi)
    keep = np.ones(draw.size, dtype=bool)
    local = np.zeros(draw.size, dtype=bool)
    if refine and draw.size:
        keep = np.abs(first_ring_misfit(run, ref, spec, draw, root)) < ROOT_TOLERANCE
        local = wall_at(run, draw, root)[1]
    draw, root, rising, local = draw[keep], root[keep], rising[keep], local[keep]
    M = max(1, int(np.bincount(draw, minlength=n).max(initial=0)))
    out = np.full((n, M), np.nan)
    stable = np.zeros((n, M), dtype=bool)
    loc = np.zeros((n, M), dtype=bool)
    col = np.zeros(draw.size, dtype=int)
    for j in range(1, draw.size):  # draws are sorted: number the points of each draw
        col[j] = col[j - 1] + 1 if draw[j] == draw[j - 1] else 0
    out[draw, col], stable[draw, col], loc[draw, col] = root, rising, local
    return OperatingPoints(out, stable, loc)


def nearest_point(points: np.ndarray, usable: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """Per draw, the usable point nearest ``ratio`` on a log scale (NaN if none)."""
    dist = np.where(usable, np.abs(np.log(points / ratio[:, None])), np.inf)
    j = np.argmin(dist, axis=1)
    pick = points[np.arange(points.shape[0]), j]
    return np.where(np.isfinite(dist.min(axis=1)), pick, np.nan)


def continuation_path(P_ref, U_ref, P, U):
    """Return the (P, U) steps from the reference run to a candidate: P first, then U.

    Each step changes P or U by at most :data:`CONTINUATION_STEP`; the candidate is last.
    """

    def steps(a, b):
        k = int(np.ceil(abs(np.log(b / a)) / np.log(CONTINUATION_STEP) - 1e-9))
        return np.geomspace(a, b, k + 1)[1:] if k else np.array([])

    path = [(p, U_ref) for p in steps(P_ref, P)] + [(P, u) for u in steps(U_ref, U)]
    return path if path else [(P, U)]


@dataclass(frozen=True)
class OperatingPoint:
    """The operating point a candidate reaches, per draw, and what the choice rests on."""

    params: np.ndarray  # (n, NPAR) kernel rows at the reached point
    local: np.ndarray  # the wall sits at its local fluidity
    logv: np.ndarray  # (n, rings) at the reference rings
    jac: np.ndarray  # (n, rings, NPAR)
    solved: np.ndarray
    points: np.ndarray  # operating points per draw (stable and unstable)
    stable_points: np.ndarray  # stable ones
    other_local: np.ndarray  # a stable point in the other wall regime exists
    other: tuple | None = None  # (params, local, logv, jac, solved) there, where it exists


def operating_point(
    theta, ref: Reference, spec, P: float, U: float, *, wall_ratio: float | None = None
) -> OperatingPoint:
    """Return the operating point per draw of a run at pressure P and wall speed U.

    Rate controlled (``wall_ratio`` None): the wall stress at which the first ring moves
    at the reference run's observed fraction of the wall speed. Every operating point is
    found (:func:`operating_points`); where a draw has more than one stable point, the
    cell reaches the one it is carried to continuously from the reference run's own
    state as the pressure and then the wall speed are moved from the reference's to the
    candidate's (:func:`continuation_path`): a creeping wall stays on its branch until
    that branch ends and the flow jumps to the yielded one, as a lab raising the wall
    speed sees. Stress controlled (``wall_ratio = S0 / (mu_s P)`` given, > 1): one point,
    the wall yielded at its local fluidity.
    """
    ds = ref.ds
    n = theta.shape[0]
    rings = ds.r[ring_mask(ds)]
    if wall_ratio is not None:
        run = run_inputs(theta, ref, P, U)
        reached = np.full(n, float(wall_ratio))
        params, local = wall_at(run, np.arange(n), wall_ratio, local_only=True)
        ones = np.ones(n, dtype=int)
        points = OperatingPoints(np.full((n, 1), wall_ratio), ones[:, None] > 0, local[:, None])
        counts, stable_counts = ones, ones
    else:
        ratio = reference_ratio(theta, ref)
        for P_k, U_k in continuation_path(ds.P, ds.wall_speed, P, U)[:-1]:
            run_k = run_inputs(theta, ref, P_k, U_k)
            pts = operating_points(run_k, ref, spec, refine=False)
            nxt = nearest_point(pts.ratio, pts.stable, ratio)
            ratio = np.where(np.isfinite(nxt), nxt, ratio)
        run = run_inputs(theta, ref, P, U)
        points = operating_points(run, ref, spec)
        reached = nearest_point(points.ratio, points.stable, ratio)
        unstable_only = ~np.isfinite(reached)
        reached[unstable_only] = nearest_point(points.ratio, np.isfinite(points.ratio), ratio)[
            unstable_only
        ]
        found = np.isfinite(reached)
        params, local = wall_at(run, np.arange(n), np.where(found, reached, 1.0))
        counts, stable_counts = points.count, (points.stable & np.isfinite(points.ratio)).sum(1)
    in_other = points.stable & (points.local != local[:, None]) & np.isfinite(points.ratio)
    other = in_other.any(1)

    def at(params):
        layout, offsets, r_eval = run_layout(ds, spec, n, rings)
        logv, jac = kernel.log_speed_batch(params, layout, offsets, r_eval)
        logv = logv.reshape(n, rings.size)
        jac = jac.reshape(n, rings.size, kernel.NPAR)
        solved = np.isfinite(logv).all(axis=1) & (params[:, COLUMN["g_i"]] > 0)
        if wall_ratio is None:
            solved &= np.abs(logv[:, 0] - run.target) < ROOT_TOLERANCE
        return logv, jac, solved

    logv, jac, solved = at(params)
    elsewhere = None
    if other.any():  # the other regime's stable point nearest the reached one
        alt = nearest_point(points.ratio, in_other, np.where(np.isfinite(reached), reached, 1.0))
        alt_params, alt_local = wall_at(run, np.arange(n), np.where(other, alt, 1.0))
        alt_logv, alt_jac, alt_solved = at(alt_params)
        elsewhere = (alt_params, alt_local, alt_logv, alt_jac, alt_solved & other)
    return OperatingPoint(
        params, local, logv, jac, solved, counts, stable_counts, other, elsewhere
    )


def reference_ratio(theta, ref: Reference) -> np.ndarray:
    """Return the reference run's wall stress ratio per draw, in the candidate's mu_s P."""
    ds = ref.ds
    if ref.draws.get("S0") is not None:
        S0 = ref.draws["S0"]
    elif ds.tau_i is not None:
        S0 = np.full(theta.shape[0], ds.tau_i)
    else:
        return np.ones(theta.shape[0])
    return S0 / (theta[:, RANKED.index("mu_s")] * ds.P)
