"""Each ring's speed v, its error v_se and the velocity fluctuation delta_v.

v is the duration-weighted mean of the ring's samples, its error from block means
with the positional noise counted once per track piece (:func:`_ring_speeds`); the
ring's radius is where its local exponential profile takes that mean, delta_v the
spread of the one-frame speeds about it with the noise's share taken out, and the
rows become the profile table (:func:`_finish_rings`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from bayes_rheo.tracks.blocks import BLOCK_TAUS, _block_mean_se, _block_variance_scale
from bayes_rheo.tracks.cell import Cell, TracksError
from bayes_rheo.tracks.noise import _Noise


@dataclass
class _Ring:
    """A ring's profile row and what its radius, delta_v and v_se still need."""

    ring: int  # index among the ring edges
    row: dict
    samples: pd.DataFrame
    fluct2: float  # the block variance of the mean, corrected
    floor: float  # the ring's tracking floor [m/s]
    n: float  # frames summed over its samples
    tau: float  # correlation time of the ring-mean speed [frames]
    block: int  # block length [frames]


@dataclass
class _Rings:
    kept: list[_Ring]
    dropped_samples: int
    dropped_blocks: int
    n_rings: int
    n_frames: int


def _ring_speeds(samples, n_rings, n_frames, block_of, tau_of, noise: _Noise, cell) -> _Rings:
    """Each ring's mean speed and its standard error from block means (rings too thin dropped)."""
    prof, fps, sigma = cell.profile, cell.tracks.frame_rate, noise.sigma
    kept, dropped = [], {"samples": 0, "blocks": 0}
    by_ring = dict(tuple(samples.groupby("ring")))
    for k in range(n_rings):
        g = by_ring.get(k)
        if g is None or len(g) < prof.min_samples:
            dropped["samples"] += 1
            continue
        if n_frames // block_of[k] < prof.min_blocks:
            dropped["blocks"] += 1
            continue
        # each sample weighs its duration in frames: the mean is displacement over time,
        # which telescopes along a track piece through missed frames
        weight = g["frames"].to_numpy()
        v, naive, n_blocks = _block_mean_se(
            g["u"].to_numpy(), g["block"].to_numpy(), prof.min_blocks, weight
        )
        if not np.isfinite(naive) or naive <= 0:
            dropped["blocks"] += 1
            continue
        # The positional noise of a track piece telescopes: it enters the mean once per
        # piece (variance 2 sigma^2 f^2 K / N^2, the ring's floor), but the block means
        # see it once per piece and block. Take that excess out of the block variance.
        n = float(weight.sum())
        pieces = g["piece"].nunique()
        segments = len(g.drop_duplicates(["piece", "block"]))
        floor_k = math.sqrt(2.0 * pieces) * sigma * fps / n
        excess = (
            0.0 if noise.bounds_only else 2.0 * (sigma * fps) ** 2 * (segments - pieces) / n**2
        )
        fluct2 = max(naive**2 - excess, 0.0)
        # block means read the correlated fluctuations' variance short, and an se from
        # few blocks has a t's tails: v_se carries both
        tau_k = tau_of[k] if np.isfinite(tau_of[k]) else block_of[k] / BLOCK_TAUS
        fluct2 *= _block_variance_scale(tau_k, block_of[k], n_blocks)
        v_se = math.sqrt(fluct2 + floor_k**2)
        row = {"r": float(g["r"].mean()), "v": abs(v), "v_se": v_se}
        kept.append(_Ring(k, row, g, fluct2, floor_k, n, tau_k, block_of[k]))
    return _Rings(kept, dropped["samples"], dropped["blocks"], n_rings, n_frames)


def _finish_rings(rings: _Rings, noise: _Noise, phi_of, cell: Cell, messages) -> pd.DataFrame:
    """Each ring's radius, delta_v, final v_se and phi; the profile table, with its notes.

    v changes across a ring: by e^(kappa dr), with kappa = d log v / dr from the
    neighbouring rings. The ring's r is where that local exponential equals the ring
    mean (not the samples' mean radius, which biases v by ~w^2 kappa^2 / 24), and dv is
    the spread about the local mean, not across the ring's shear.
    """
    prof, fps, sigma = cell.profile, cell.tracks.frame_rate, noise.sigma
    rows = [ring.row for ring in rings.kept]
    kappa, curvature = _log_slope(rows)
    no_phi, no_dv, dv_radii = [], [], []
    for ring, kap, curv in zip(rings.kept, kappa, curvature, strict=True):
        row, g = ring.row, ring.samples
        rj = g["r"].to_numpy()
        rbar = row["r"]
        if kap != 0.0:
            row["r"] = rbar + _mean_radius(rj - rbar, kap, curv)
        # the local quadratic of log v is itself uncertain: a quarter of its curvature
        # term, log of the ring mean moved by ~ curv var(r) / 2, goes into v_se
        one = g[g["one_frame"]]
        local = np.exp(kap * (one["r"].to_numpy() - row["r"]))
        row["dv"], row["dv_se"] = math.nan, math.nan
        if not noise.bounds_only:
            row["dv"], row["dv_se"] = _fluctuation(
                one, row["v"], local, sigma * fps, 2.0 * fps**2 * noise.sigma2_se,
                prof.min_blocks, tau=ring.tau, block=ring.block,
            )  # fmt: skip
        if not np.isfinite(row["dv"]):
            no_dv.append(f"{row['r']:.4g}")
        dv_radii.append(one["r"].to_numpy() - row["r"])
        # The noise subtraction can take out all the block variance where the noise
        # dominates it, leaving the floor term alone. The ring's own fluctuations, each
        # grain's correlated over tau frames, keep at least dv^2 tau / N of it.
        # (the correlation time the ring's blocks were cut for, BLOCK_TAUS to a block)
        fluct2 = ring.fluct2
        if np.isfinite(row["dv"]):
            fluct2 = max(fluct2, row["dv"] ** 2 * (ring.block / BLOCK_TAUS) / ring.n)
        row["v_se"] = math.hypot(
            math.sqrt(fluct2 + ring.floor**2), row["v"] * 0.125 * abs(curv) * float(np.var(rj))
        )
        if phi_of is not None:
            row["phi"], row["phi_se"], why = phi_of[ring.ring]
            if why:
                no_phi.append(f"r = {row['r']:.4g} m ({why})")
    _fluctuation_at_ring_radius(rows, dv_radii)
    n_rings, n_frames = rings.n_rings, rings.n_frames
    if rings.dropped_samples:
        messages.append(
            f"dropped {rings.dropped_samples} of {n_rings} rings with fewer than "
            f"profile.min_samples = {prof.min_samples} grain-frame samples"
        )
    if no_dv and noise.bounds_only:
        messages.append(
            f"delta_v left out in all {len(rows)} rings: the positional noise, taken as an "
            "upper bound (above), cannot be subtracted from the speeds' variance"
        )
    elif no_dv:
        messages.append(
            f"delta_v left out in {len(no_dv)} of {len(rows)} rings (r = {', '.join(no_dv)} m): "
            "their fluctuation variance is not resolved from the positional noise's share "
            "(less than twice its standard error, which carries the noise estimate's own)"
        )
    if no_phi:
        messages.append(
            f"phi left out in {len(no_phi)} of {len(rows)} rings: " + ", ".join(no_phi)
        )
    if rings.dropped_blocks:
        messages.append(
            f"dropped {rings.dropped_blocks} of {n_rings} rings whose speeds stay correlated "
            f"so long that the {n_frames} frames hold fewer than profile.min_blocks = "
            f"{prof.min_blocks} independent blocks"
        )
    if len(rows) < 3:
        raise TracksError(
            f"{cell.path}: only {len(rows)} ring(s) have enough samples for a profile; "
            "expected a longer record, more grains in the field or wider rings "
            "(profile.ring_width)"
        )
    table = pd.DataFrame(rows)
    if "phi" in table and table["phi"].isna().all():
        table = table.drop(columns=["phi", "phi_se"])
    return table


def _mean_radius(x: np.ndarray, slope: float, curvature: float) -> float:
    """Offset from the samples' mean radius at which the ring-mean speed is reached.

    With ``log v = slope x + curvature x^2 / 2`` about the samples' mean radius, solve
    ``slope y + curvature y^2 / 2 = log mean(v(x))`` for y, the root nearest zero
    (exact for a locally quadratic log v; the exponential when curvature is 0).
    """
    target = float(np.log(np.mean(np.exp(slope * x + 0.5 * curvature * x * x))))
    if curvature == 0.0:
        return target / slope
    disc = slope * slope + 2.0 * curvature * target
    if disc < 0:
        return target / slope
    roots = (-slope + np.array([1.0, -1.0]) * math.sqrt(disc)) / curvature
    return float(roots[np.argmin(np.abs(roots))])


def _log_slope(rows: list[dict]) -> tuple[list[float], list[float]]:
    """Slope and curvature of log v in r at each ring, from its neighbours.

    The parabola through the ring and its two neighbours; at the first and the last
    ring, through it and the next two inward (a secant there gives the slope half a
    ring inward, and near a wall, where log v bends most, that biases the ring's
    radius). Both are 0 where v is at the tracking noise (or a neighbour is), and the
    curvature where fewer than three rings are resolved.
    """
    r = np.array([row["r"] for row in rows])
    lv = np.log([row["v"] for row in rows])
    resolved = np.array([row["v"] > 3 * row["v_se"] for row in rows])
    n = len(rows)
    slope, curvature = [], []
    for k in range(n):
        if n >= 3:
            lo = min(max(k - 1, 0), n - 3)
            near = [lo, lo + 1, lo + 2]
        else:
            near = [0, n - 1]
        if len(set(near)) < 2 or not resolved[near].all():
            slope.append(0.0)
            curvature.append(0.0)
            continue
        if len(near) == 2:
            slope.append(float((lv[near[1]] - lv[near[0]]) / (r[near[1]] - r[near[0]])))
            curvature.append(0.0)
            continue
        c2, c1, _ = np.polyfit(r[near] - r[k], lv[near], 2)
        slope.append(float(c1))
        curvature.append(float(2 * c2))
    return slope, curvature


def _fluctuation_at_ring_radius(rows: list[dict], offsets: list[np.ndarray]) -> None:
    """Each ring's delta_v at its radius, not averaged over the ring's shear.

    A ring's fluctuation is the root mean square over its samples; where delta_v
    changes across the ring as ``e^(s x + c x^2 / 2)`` (slope and curvature of log
    delta_v from the neighbouring rings, ``x`` a sample's offset from the ring's
    radius), that is ``sqrt(mean e^(2 s x + c x^2))`` times delta_v at the ring's
    radius, the radius v is reported at. Rings without delta_v are skipped.
    """
    have = [k for k, row in enumerate(rows) if np.isfinite(row["dv"])]
    if len(have) < 2:
        return
    slope, curvature = _log_slope(
        [{"r": rows[k]["r"], "v": rows[k]["dv"], "v_se": rows[k]["dv_se"]} for k in have]
    )
    for k, s, c in zip(have, slope, curvature, strict=True):
        x = offsets[k]
        if x.size == 0 or (s == 0.0 and c == 0.0):
            continue
        share = math.sqrt(float(np.mean(np.exp(2.0 * s * x + c * x * x))))
        rows[k]["dv"] /= share
        rows[k]["dv_se"] /= share


def _fluctuation(
    one: pd.DataFrame,
    v: float,
    local: np.ndarray,
    noise_speed: float,
    noise_var_se: float,
    min_blocks: int,
    *,
    tau: float,
    block: int,
):
    """Velocity fluctuation about the local mean with the tracking noise removed, and its se.

    ``local`` is each sample's mean speed relative to the ring's, ``e^(kappa (r_j - r))``.
    A one-frame displacement carries noise of variance ``2 sigma^2 f^2`` in ``u``, known
    to ``noise_var_se``; where grains creep that share can be thousands of times the
    fluctuations' variance, and its error then dominates the fluctuation's: it is carried
    into the se, and a fluctuation variance below twice its se is not resolved (NaN).
    The block means of ``u^2`` are read as v's are (:func:`_block_variance_scale`), the
    square of a Gaussian series correlated as ``rho^k`` being correlated as ``rho^(2k)``
    (``tau`` is the ring mean's integrated autocorrelation time, ``block`` its blocks').
    """
    if len(one) < 20:
        return math.nan, math.nan
    u = one["u"].to_numpy() - v * local
    blocks = one["block"].to_numpy()
    noise = 2.0 * noise_speed**2
    var = float(np.mean(u**2)) - noise
    _, se_var, n_blocks = _block_mean_se(u**2, blocks, min_blocks)
    if not np.isfinite(se_var) or se_var <= 0:
        return math.nan, math.nan
    rho2 = ((tau - 1.0) / (tau + 1.0)) ** 2
    se_var *= math.sqrt(_block_variance_scale((1.0 + rho2) / (1.0 - rho2), block, n_blocks))
    se_var = math.hypot(se_var, noise_var_se)
    if var <= 2.0 * se_var:
        return math.nan, math.nan  # not resolved from the tracking noise
    dv = math.sqrt(var)
    return dv, se_var / (2.0 * dv)  # delta method: d sqrt(x) = dx / (2 sqrt(x))
