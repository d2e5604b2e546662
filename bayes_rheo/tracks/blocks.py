"""Time blocks: correlation times, block lengths and means with their errors from blocks.

A ring's speed is correlated in time; its error comes from means over blocks
``BLOCK_TAUS`` integrated autocorrelation times long (:func:`_block_lengths`, the
positional noise's share of the autocovariance taken out by :func:`_tau_signal`),
read as a ratio estimator's (:func:`_block_mean_se`) and scaled for the blocks' finite
length and number (:func:`_block_variance_scale`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from bayes_rheo.tracks.cell import Cell

#: Blocks are this many integrated autocorrelation times long.
BLOCK_TAUS = 4.0


def _tau_signal(means: np.ndarray, counts: np.ndarray, noise_speed: float) -> float:
    """Integrated autocorrelation time [frames] of a ring's speed fluctuations.

    ``means`` is the ring's mean ``u`` per frame (``counts`` samples each). Positional
    noise adds ``2 s^2 / n`` to each frame's variance and ``-s^2 / n`` to the
    covariance at lag 1 (``s = sigma f``, the displacement noise telescopes); it is taken
    out of the autocovariance before Geyer's initial positive sequence sums it, so a
    noise-dominated series no longer looks uncorrelated. NaN where the fluctuations are
    less than a tenth of the series' variance (the noise hides them).
    """
    x = np.asarray(means, float)
    if x.size < 20 or np.std(x) == 0:
        return 1.0
    x = x - x.mean()
    n = x.size
    spec = np.fft.rfft(x, 2 * n)
    acov = np.fft.irfft(spec * np.conj(spec))[:n] / n
    noise = noise_speed**2 * float(np.mean(1.0 / np.asarray(counts, float)))
    acov[0] -= 2.0 * noise
    acov[1] += noise
    if acov[0] <= 0.1 * (acov[0] + 2.0 * noise):
        return math.nan
    rho = acov / acov[0]
    tau = -1.0
    for m in range(n // 2):
        pair = rho[2 * m] + rho[2 * m + 1]
        if pair <= 0:
            break
        tau += 2.0 * pair
    return max(1.0, tau)


def _block_variance_share(tau: float, frames: int) -> float:
    """Share of a mean's variance that means over blocks of ``frames`` frames show.

    For a series correlated as ``rho^k`` with integrated autocorrelation time ``tau``
    (``rho = (tau - 1) / (tau + 1)``), a block's sum has variance
    ``s^2 [b tau - 2 rho (1 - rho^b) / (1 - rho)^2]`` against the ``s^2 b tau`` of the
    long record: 0.875 for blocks four integrated autocorrelation times long.
    """
    rho = (tau - 1.0) / (tau + 1.0)
    if rho <= 0.0 or frames < 1:
        return 1.0
    return 1.0 - 2.0 * rho * (1.0 - rho**frames) / (frames * (1.0 - rho) * (1.0 + rho))


def _block_variance_scale(tau: float, frames: int, n_blocks: int) -> float:
    """Factor on a block-means variance for the Gaussian error a likelihood takes.

    Blocks of finite length read a correlated series' variance short (by
    :func:`_block_variance_share`), and an se from ``B`` blocks spreads as Student's t
    with ``B - 1`` degrees of freedom, whose variance is ``(B - 1) / (B - 3)`` times the
    Gaussian's.
    """
    dof = n_blocks - 1
    return dof / (dof - 2) / _block_variance_share(tau, frames)


def _block_mean_se(values, blocks, n_blocks_min, weights=None):
    """Weighted mean of ``values`` and its standard error from block means.

    The variance of a ratio estimator over blocks: ``B / (B - 1) sum n_b^2 (m_b - m)^2 / N^2``
    with ``n_b`` the weight of block b and ``N`` the total.
    """
    ids, inv = np.unique(blocks, return_inverse=True)
    w = np.ones(len(values)) if weights is None else np.asarray(weights, float)
    n = np.bincount(inv, w)
    s = np.bincount(inv, w * values)
    N = n.sum()
    mean = s.sum() / N
    B = len(ids)
    if B < n_blocks_min:
        return mean, math.nan, B
    m = s / n
    var = B / (B - 1) * np.sum(n**2 * (m - mean) ** 2) / N**2
    return mean, math.sqrt(var), B


def _block_lengths(samples: pd.DataFrame, cell: Cell, sigma: float):
    """Each ring's block length [frames] and correlation time of its ring-mean speed.

    Four integrated autocorrelation times of its ring-mean series, the positional
    noise's share taken out, so that block means are close to independent; a ring whose
    fluctuations the noise hides takes the median measured ring's, and no ring's blocks
    are shorter than that.
    """
    fps = cell.tracks.frame_rate
    block_of, tau_of = {}, {}
    for k, g in samples.groupby("ring"):
        if len(g) < cell.profile.min_samples:
            continue
        per_frame = g.groupby("frame")["u"].agg(["mean", "size"])
        tau = _tau_signal(per_frame["mean"].to_numpy(), per_frame["size"].to_numpy(), sigma * fps)
        block_of[int(k)] = max(1, math.ceil(BLOCK_TAUS * tau)) if np.isfinite(tau) else 0
        tau_of[int(k)] = tau
    measured = [b for b in block_of.values() if b > 0]
    if block_of:
        typical = int(np.median(measured)) if measured else 1
        block_of = {k: max(b, typical) for k, b in block_of.items()}
    return block_of, tau_of
