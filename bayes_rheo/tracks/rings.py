"""Rings about the centre: their edges, and each displacement sample in its ring.

Rings are ``ring_width`` grain diameters wide, the first centred on the layer of grains
touching the inner wall (:func:`ring_edges`); an inner edge inside a layer of grains
moves into the gap beside it (:func:`edges_between_layers`). A sample's ring is read
from its grain's radius averaged over a few frames, with hysteresis at the edges
(:func:`_rings_with_hysteresis`), so that positional noise does not cut tracks into
pieces; :func:`_ring_samples` makes the samples and checks their units and coverage.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pandas as pd

from bayes_rheo.tracks.cell import Cell, TracksError

#: A ring speed this many times the wall speed means pixels read as metres.
FAST_FACTOR = 10.0
#: A sample's ring is read from its grain's radius averaged over this many frames each side.
RING_SMOOTHING_FRAMES = 5
#: A grain moves to the next ring once past the edge by this many grain diameters.
RING_HYSTERESIS_D = 0.1
#: The radial density of grains is smoothed over this many grain diameters (an sd).
LAYER_SMOOTHING_D = 0.05
#: A gap between layers is this many grain diameters either side of its least dense point.
LAYER_GAP_D = 0.1
#: ... and holds so few grains that a packing without layers would leave it this rarely.
LAYER_GAP_CHANCE = 1e-4
#: Chance that a ring seen all round shows an empty arc as wide as the check's.
ARC_FALSE_ALARM = 1e-4


def _ring_samples(d: pd.DataFrame, cell: Cell, messages: list[str]):
    """Azimuthal speed samples of consecutive sightings of a grain, each in its ring.

    Returns the samples (``r, u, ring, frame, one_frame, frames, dr, piece``; ``u``
    signed so that the grains next to the inner wall move forward) and the ring edges.
    """
    tr, prof = cell.tracks, cell.profile
    p = d["particle"].to_numpy()
    f = d["frame"].to_numpy()
    rr = d["r"].to_numpy()
    th = d["theta"].to_numpy()
    gap = np.diff(f)
    pair = (p[1:] == p[:-1]) & (gap >= 1) & (gap <= tr.memory + 1)
    i = np.flatnonzero(pair)
    dt = gap[i] / tr.frame_rate
    dtheta = np.angle(np.exp(1j * (th[i + 1] - th[i])))
    r_mid = 0.5 * (rr[i] + rr[i + 1])
    u = r_mid * dtheta / dt
    # A sample's ring from its grain's radius averaged over a few frames, changed only
    # once that radius is RING_HYSTERESIS_D grain diameters past the edge: positional
    # noise or a rattle would move a grain near an edge back and forth between two rings,
    # cutting its track into pieces whose noise no longer telescopes.
    r_smooth = _track_mean(rr, p, RING_SMOOTHING_FRAMES)
    r_ring = 0.5 * (r_smooth[i] + r_smooth[i + 1])
    nominal = ring_edges(cell.R_i, cell.R_o, cell.d, prof.ring_width)
    edges = edges_between_layers(nominal, r_ring, cell.d, int(np.ptp(f)) + 1)
    n_rings = len(edges) - 1
    moved = np.flatnonzero(edges != nominal)
    if moved.size:
        messages.append(
            f"{moved.size} ring edge(s) moved into the gaps between layers of grains, so "
            "that no layer is split between two rings (r = "
            + ", ".join(f"{nominal[k]:.4g} to {edges[k]:.4g}" for k in moved)
            + " m)"
        )
    ring = _rings_with_hysteresis(
        r_ring, np.r_[True, np.diff(i) != 1], edges, RING_HYSTERESIS_D * cell.d
    )
    ok = (ring >= 0) & (ring < n_rings)
    # a new track piece starts wherever the previous sample is not its predecessor
    piece = np.cumsum(np.r_[True, np.diff(i) != 1] | np.r_[True, np.diff(ring) != 0])
    samples = pd.DataFrame(
        {
            "r": r_mid,
            "u": u,
            "ring": ring,
            "frame": f[i],
            "one_frame": gap[i] == 1,
            "frames": gap[i],
            "dr": rr[i + 1] - rr[i],
            "piece": piece,
        }
    )[ok]
    if samples.empty:
        raise TracksError(
            f"{cell.path}: no grain is seen in two frames within memory = {tr.memory}: "
            "expected tracks (a particle column) or positions that trackpy can link"
        )
    if tr.field is None:
        _check_whole_rings(d, edges, cell)
    # sense of rotation: the grains next to the inner wall move forward
    inner = samples[samples["ring"] == samples["ring"].min()]
    sense = 1.0 if inner["u"].mean() >= 0 else -1.0
    samples["u"] *= sense
    messages.append(
        "the inner wall turns "
        + ("counter-clockwise" if sense > 0 else "clockwise")
        + " in the x, y frame (the sense of the grains next to it)"
    )
    # unit check: nothing in the cell moves much faster than the wall
    fastest = samples.groupby("ring")["u"].mean().abs().max()
    if fastest > FAST_FACTOR * cell.wall_speed:
        raise TracksError(
            f"{cell.path}: tracks.pixel_size: grains move at up to {fastest:.3g} m/s, "
            f"{fastest / cell.wall_speed:.0f} times the wall speed {cell.wall_speed:g} m/s: "
            "are x and y pixels read as metres, or is frame_rate wrong? expected speeds "
            "up to the wall speed"
        )
    return samples, edges


def ring_edges(R_i: float, R_o: float, d: float, ring_width: float) -> np.ndarray:
    """Edges [m] of rings ``ring_width`` grain diameters wide, the wall layer in the first.

    The grains touching the inner wall have their centres at ``R_i + d/2``: rings
    from ``R_i`` would put an edge there (at the default half-diameter width) and split
    that layer, the fastest and most informative one, in two. The first ring is centred
    on it instead (it starts at ``R_i + d/2 - w/2``, no closer than ``R_i``), and the
    rings follow at width ``w`` while they fit inside ``R_o``.
    """
    w = ring_width * d
    start = max(R_i, R_i + 0.5 * d - 0.5 * w)
    n = int(np.floor((R_o - start) / w + 1e-9))
    return start + w * np.arange(n + 1)


def edges_between_layers(edges: np.ndarray, r: np.ndarray, d: float, frames: int = 1):
    """Move inner ring edges that cut through a layer of grains into the gap beside it.

    Next to a wall, nearly equal grains order into layers ~0.87 d apart, and a ring
    edge inside a layer splits it into two rings of the same radius (the grains that
    happen to sit on either side). ``r`` are the samples' radii over ``frames`` frames,
    so that a count of samples over ``frames`` is a number of grains. An inner edge
    where grains sit (the smoothed density above a quarter of the cell's mean) moves to
    the least dense point within 0.4 ring widths of it if that point is a gap: the
    grains within ``LAYER_GAP_D`` of it are so few that as many grains spread evenly
    over the annulus (Poisson) would leave so few with a chance below
    ``LAYER_GAP_CHANCE``.
    Grains at random do not move the edges, however few; the first and last edges
    never move.
    """
    from scipy.ndimage import gaussian_filter1d
    from scipy.stats import poisson

    edges = np.asarray(edges, float)
    r = np.asarray(r, float)
    step = d / 100.0
    bins = np.arange(edges[0], edges[-1] + step, step)
    if edges.size < 3 or bins.size < 3:
        return edges.copy()
    counts = np.histogram(r, bins)[0].astype(float) / frames  # grains per bin
    density = gaussian_filter1d(counts, LAYER_SMOOTHING_D * d / step, mode="constant")
    centres = 0.5 * (bins[1:] + bins[:-1])
    mean = density.mean()
    cumulative = np.r_[0.0, np.cumsum(counts)]
    # grains spread evenly over the annulus they reach (their centres stay half a grain
    # from a wall): their number per unit radius grows as r
    reach = np.clip(bins, r.min(), r.max()) ** 2 if r.size else bins**2
    area = cumulative[-1] / max(reach[-1] - reach[0], np.finfo(float).tiny)
    half = int(round(LAYER_GAP_D * d / step))
    out = edges.copy()
    for k in range(1, edges.size - 1):
        width = min(edges[k] - edges[k - 1], edges[k + 1] - edges[k])
        window = np.flatnonzero(np.abs(centres - edges[k]) <= 0.4 * width)
        if window.size == 0 or np.interp(edges[k], centres, density) <= 0.25 * mean:
            continue
        low = window[np.argmin(density[window])]
        lo, hi = max(low - half, 0), min(low + half + 1, counts.size)
        grains = cumulative[hi] - cumulative[lo]
        expected = area * (reach[hi] - reach[lo])
        if poisson.cdf(math.floor(grains), expected) < LAYER_GAP_CHANCE:
            out[k] = centres[low]
    return out


def _rings_with_hysteresis(r: np.ndarray, new: np.ndarray, edges, margin: float) -> np.ndarray:
    """Ring index of each sample from its radius ``r`` [m], with hysteresis.

    Along a track (``new`` marks where one starts) the ring changes only when ``r``
    leaves the current ring by more than ``margin`` [m]; -1 below the rings, ``len(edges)
    - 1`` above them.
    """
    return _assign_rings(
        np.ascontiguousarray(r, dtype=np.float64),
        np.asarray(new, np.bool_),
        np.ascontiguousarray(edges, dtype=np.float64),
        float(margin),
    )


@numba.njit(cache=True)
def _assign_rings(r, new, edges, margin):  # pragma: no cover - compiled
    out = np.empty(r.size, np.int64)
    n = edges.size - 1
    k = -1
    for j in range(r.size):
        if new[j] or k < 0 or k >= n or r[j] < edges[k] - margin or r[j] > edges[k + 1] + margin:
            k = np.searchsorted(edges, r[j], side="right") - 1
        out[j] = k
    return out


def _track_mean(x: np.ndarray, track: np.ndarray, half: int) -> np.ndarray:
    """Centred moving mean of ``x`` over ``2 half + 1`` detections within each track.

    ``x`` is sorted by track (then frame); the window is cut at each track's ends.
    """
    n = len(x)
    pos = np.arange(n)
    new = np.r_[True, track[1:] != track[:-1]]
    start = np.maximum.accumulate(np.where(new, pos, 0))
    end = np.r_[np.flatnonzero(new)[1:], n][np.cumsum(new) - 1] - 1
    lo = np.maximum(pos - half, start)
    hi = np.minimum(pos + half, end)
    c = np.r_[0.0, np.cumsum(x)]
    return (c[hi + 1] - c[lo]) / (hi - lo + 1)


def _check_whole_rings(d: pd.DataFrame, edges, cell: Cell) -> None:
    """Without a field of view, every ring must be seen all round (or phi would be wrong).

    A ring of m grains at random angles has its largest empty arc beyond g with
    probability about ``m (1 - g / 2 pi)^(m - 1)``; a ring is said to be seen in part
    only where that is below ``ARC_FALSE_ALARM``, so sparse rings of grains at rest are
    not taken for a field limit.
    """
    ring = np.searchsorted(edges, d["r"].to_numpy(), side="right") - 1
    theta = d["theta"].to_numpy()
    inside = ring[(ring >= 0) & (ring < len(edges) - 1)]
    counts = np.bincount(inside, minlength=len(edges) - 1)
    typical = np.median(counts[counts > 0])
    for k in np.unique(inside):
        t = np.sort(theta[ring == k])
        grains = d["particle"].to_numpy()[ring == k]
        m = np.unique(grains).size
        # a ring at the edge of the grains' range (half a grain from a wall) is thinly
        # filled, not unseen: only well-filled rings can tell
        if m < 10 or t.size < max(cell.profile.min_samples, 0.25 * typical):
            continue
        gaps = np.diff(np.r_[t, t[0] + 2 * np.pi])
        chance = 2 * np.pi * (1 - (ARC_FALSE_ALARM / m) ** (1 / (m - 1)))
        if gaps.max() > max(np.deg2rad(45), chance):
            raise TracksError(
                f"{cell.path}: tracks.field: the ring at r = {edges[k]:.4g} m is seen over "
                f"only part of the circle (no grain in a {np.rad2deg(gaps.max()):.0f} degree "
                "arc); expected tracks.field, the camera's field of view [x_min, x_max, "
                "y_min, y_max], when the camera sees part of the cell"
            )
