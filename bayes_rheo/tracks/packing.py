"""Packing fraction phi per ring: the grains' area over the ring's area in view.

Each grain's area (a disk) is shared among the rings it overlaps (:func:`ring_overlap`),
a grain counts through its missed frames, and a ring's area is taken inside the
camera's field (:func:`_visible_fraction`); the error is the time blocks' and the
ring's sampling of the packing (:func:`_packing`).
"""

from __future__ import annotations

import math

import numpy as np

from bayes_rheo.tracks.blocks import _block_mean_se


def _packing(d, edges, block_of, f0, cell, centre, metres):
    """Phi and its se per ring: grain area over visible ring area, grains counted through gaps."""
    p = d["particle"].to_numpy()
    f = d["frame"].to_numpy()
    rr = d["r"].to_numpy()
    # a grain is present from each detection to the next one of its track (gap <= memory + 1)
    nxt_same = np.r_[(p[1:] == p[:-1]) & (np.diff(f) <= cell.tracks.memory + 1), False]
    span = np.where(nxt_same, np.r_[np.diff(f), 1], 1)
    idx = np.repeat(np.arange(len(f)), span)
    step = np.arange(len(idx)) - np.repeat(np.cumsum(span) - span, span)
    frac = step / span[idx]
    r_next = np.r_[rr[1:], rr[-1]]
    r_at = rr[idx] + frac * (r_next[idx] - rr[idx])
    frame_at = f[idx] + step
    n_rings = len(edges) - 1
    frames = np.arange(f.min(), f.max() + 1)
    visible = _visible_fraction(edges, cell.tracks.field, centre, metres)
    area = np.pi * (edges[1:] ** 2 - edges[:-1] ** 2) * visible
    # each grain's area shared among the rings it overlaps (a disk of its area): a ring
    # half a grain wide holds a whole layer's centres, and counting centres would give
    # phi > 1 there and ~0 between layers
    ring, share = ring_overlap(r_at, edges, cell.tracks.grain_area)
    counts = np.zeros((n_rings, frames.size))
    for j in range(ring.shape[1]):
        hit = share[:, j] > 0
        np.add.at(counts, (ring[hit, j], frame_at[hit] - f.min()), share[hit, j])
    out = {}
    for k in range(n_rings):
        if k not in block_of:
            continue
        blocks = (frames - f0) // block_of[k]
        if area[k] <= 0:
            out[k] = (math.nan, math.nan, "not in the field of view")
            continue
        phi_t = counts[k] * cell.tracks.grain_area / area[k]
        phi, se, _ = _block_mean_se(phi_t, blocks, 2)
        if not (0 < phi < 1) or not np.isfinite(se) or se <= 0:
            out[k] = (math.nan, math.nan, f"phi = {phi:.3g}" if np.isfinite(phi) else "no grains")
            continue
        # The time average only measures this ring's grains; as a sample of the local
        # packing (what a smooth phi(r) describes) a ring of N grains is uncertain by up
        # to phi / sqrt(N) (Poisson, the loosest arrangement): where grains barely move,
        # that is most of the error.
        grains = float(np.mean(counts[k]))
        out[k] = (phi, math.hypot(se, phi / math.sqrt(max(grains, 1.0))), "")
    return out


def _visible_fraction(edges, field, centre, metres):
    """Fraction of each ring's area inside the camera's field (rectangle, tracks' units)."""
    if field is None:
        return np.ones(len(edges) - 1)
    x0, x1, y0, y1 = field
    rng = np.random.default_rng(0)  # a fixed quadrature, not a random result
    out = []
    theta = np.linspace(0.0, 2 * np.pi, 1440, endpoint=False)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        r = np.sqrt(rng.uniform(a * a, b * b, 16))[:, None]
        px = centre[0] + r * np.cos(theta) / metres
        py = centre[1] + r * np.sin(theta) / metres
        out.append(float(np.mean((px >= x0) & (px <= x1) & (py >= y0) & (py <= y1))))
    return np.array(out)


def ring_overlap(r, edges: np.ndarray, grain_area: float) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of each grain's area inside the rings it overlaps.

    The grain as a disk of its area centred at radius ``r``, the rings as straight
    strips (the cell's radius is many grains): the part of a disk of radius ``a``
    between ``y0`` and ``y1`` from its centre is ``S(y1) - S(y0)``, with ``S(y) =
    (asin(y/a) + (y/a) sqrt(1 - (y/a)^2)) / pi`` clipped to ``[-a, a]``.

    Returns
    -------
    ring, fraction : ndarray, shape (len(r), 2 m + 1)
        The rings about each grain's own (indices may fall outside the rings, with
        fraction 0) and the fraction of its area in each; a grain's fractions sum to its
        share inside the rings.
    """
    r = np.asarray(r, float)
    edges = np.asarray(edges, float)
    a = math.sqrt(grain_area / math.pi)
    width = np.diff(edges)
    m = int(math.ceil(a / width.min()))  # a disk reaches at most m rings either side of its own
    n = edges.size - 1
    own = np.searchsorted(edges, r, side="right") - 1  # -1 below the rings, n above
    ring = own[:, None] + np.arange(-m, m + 1)[None, :]
    inside = (ring >= 0) & (ring < n)
    # the 2 m + 2 edges about each grain, the rings continued at the end rings' widths
    # outside them
    below = edges[0] - width[0] * np.arange(m + 1, 0, -1)
    ext = np.r_[below, edges, edges[-1] + width[-1] * np.arange(1, m + 2)]
    edge = ext[own[:, None] + (m + 1) + np.arange(-m, m + 2)[None, :]]
    y = np.clip((edge - r[:, None]) / a, -1.0, 1.0)
    S = (np.arcsin(y) + y * np.sqrt(1.0 - y * y)) / np.pi
    fraction = np.where(inside, np.diff(S, axis=1), 0.0)
    return ring, fraction
