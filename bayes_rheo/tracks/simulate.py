"""Simulated particle tracks in an annular cell, for tests and examples.

Grains sit in the annulus with a packing fraction phi(r) and are advected by a mean
speed v(r) (from the forward model, or any function) with velocity fluctuations: an
Ornstein-Uhlenbeck process of standard deviation dv(r) and correlation time
``corr_frames`` frames, tangential and (a tenth as strong) radial, so that
successive frames are correlated as a camera's are; a fraction ``shared`` of the
tangential fluctuation's variance is common to the grains of a layer (a band one grain
wide), as neighbours in a packing move together. The camera adds positional noise
of ``noise_px`` pixels, loses a fraction ``missing`` of the detections at random, and
sees only what lies inside its field of view, so grains enter and leave it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd


@dataclass
class SimulatedTracks:
    """Positions per frame and what made them.

    Attributes
    ----------
    tracks : pandas.DataFrame
        ``frame, x, y, particle`` in pixels, sorted by frame (trackpy's layout).
    v, dv, phi : callable
        The mean speed [m/s], fluctuation [m/s] and packing fraction as functions of r [m].
    sigma : float
        Positional noise [m].
    centre : tuple of float
        The cell's centre [px].
    grain_area : float
        Area per grain [m^2] (a disk of diameter d).
    radii : numpy.ndarray
        True radius of every grain in every frame [m], shape (frames, grains).
    """

    tracks: pd.DataFrame
    v: Callable
    dv: Callable
    phi: Callable
    sigma: float
    centre: tuple[float, float]
    grain_area: float
    radii: np.ndarray

    def packing(self, edges: np.ndarray) -> np.ndarray:
        """Return the realised packing fraction of rings with these edges [m], time-averaged.

        Each grain's area shared among the rings it overlaps
        (:func:`bayes_rheo.tracks.packing.ring_overlap`), at its true radius in every frame.
        """
        from bayes_rheo.tracks.packing import ring_overlap

        ring, share = ring_overlap(self.radii.ravel(), edges, self.grain_area)
        n = len(edges) - 1
        ok = (ring >= 0) & (ring < n)
        area = np.bincount(ring[ok], share[ok], minlength=n) * self.grain_area
        return area / len(self.radii) / (np.pi * (edges[1:] ** 2 - edges[:-1] ** 2))


def _as_function(value) -> Callable:
    if callable(value):
        return value
    return lambda r, value=float(value): np.full_like(np.asarray(r, float), value)


def simulate_tracks(
    v: Callable,
    *,
    R_i: float,
    R_o: float,
    d: float,
    dv: Callable | float = 0.0,
    phi: Callable | float = 0.8,
    frames: int = 1000,
    frame_rate: float = 30.0,
    pixel_size: float = 1e-4,
    noise_px: float = 0.1,
    centre: tuple[float, float] | None = None,
    field: tuple[float, float, float, float] | None = None,
    missing: float = 0.0,
    corr_frames: float = 3.0,
    shared: float = 0.0,
    layered: bool = False,
    rattle: float | None = None,
    max_grains: int | None = None,
    seed: int = 0,
) -> SimulatedTracks:
    """Simulate tracked grains in an annular Couette cell (inner wall turning ccw).

    Parameters
    ----------
    v : callable
        Mean tangential speed v(r) [m/s].
    R_i, R_o, d : float
        Cell radii and grain diameter [m].
    dv : callable or float
        Velocity fluctuation (standard deviation) [m/s], of r or constant.
    phi : callable or float
        Packing fraction (area fraction of disks of diameter d), of r or constant.
    frames, frame_rate : int, float
        Length of the record and frames per second.
    pixel_size, noise_px : float
        Metres per pixel and the positional noise in pixels.
    centre : (float, float), optional
        The cell's centre in pixels (default: the middle of a square image of the cell).
    field : (x_min, x_max, y_min, y_max), optional
        The camera's field of view in pixels; positions outside it are not detected.
    missing : float
        Fraction of detections lost at random.
    corr_frames : float
        Correlation time of the velocity fluctuations [frames].
    shared : float
        Fraction (0 to 1) of the tangential fluctuation's variance shared by the grains
        of a layer one grain wide (the layer a grain is in at each frame).
    layered : bool
        Grains in layers parallel to the walls, as a packing of nearly equal grains
        orders itself next to a wall: layer k at ``R_i + d/2 + k d sqrt(3)/2`` (hexagonal
        rows), each grain held to its layer's radius (radial fluctuations about it,
        ``rattle``), the layer's grains spaced by a diameter over phi.
    rattle : float, optional
        A layered grain's radial rattle about its row (sd, in grain diameters, over the
        fluctuations' correlation time). By default the distance a tenth of its velocity
        fluctuation carries it in a correlation time (as the radial fluctuation of a
        packing without layers), at most 0.05 (its cage): grains that creep barely
        rattle, grains in the sheared layer fill their cage.
    max_grains : int, optional
        Keep at most this many grains (a thinner packing, for quick tests).
    seed : int
        Random seed.
    """
    if not 0.0 <= shared <= 1.0:
        raise ValueError(f"shared: expected a fraction from 0 to 1, got {shared}")
    rng = np.random.default_rng(seed)
    v, dv, phi = _as_function(v), _as_function(dv), _as_function(phi)
    if centre is None:
        half = R_o / pixel_size * 1.02
        centre = (half, half)
    area = np.pi * d * d / 4
    if layered:
        # hexagonal rows: per layer, as many grains as give phi over its band
        band = d * np.sqrt(3) / 2
        rows = R_i + d / 2 + band * np.arange(int((R_o - R_i - d) / band) + 1)
        per = [rng.poisson(float(phi(x)) * 2 * np.pi * x * band / area) for x in rows]
        r0 = np.repeat(rows, per)
        row_of = np.repeat(np.arange(rows.size), per)
    else:
        # grains per ring of width d/2 from phi(r)
        edges = np.arange(R_i + d / 2, R_o - d / 2 + 1e-12, d / 2)
        radii = []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            mid = 0.5 * (a + b)
            n = rng.poisson(float(phi(mid)) * np.pi * (b * b - a * a) / area)
            radii.append(np.sqrt(rng.uniform(a * a, b * b, n)))
        r0 = np.concatenate(radii)
    if max_grains is not None and r0.size > max_grains:
        keep = rng.choice(r0.size, max_grains, replace=False)
        r0 = r0[keep]
        if layered:
            row_of = row_of[keep]
    n = r0.size
    theta = rng.uniform(0, 2 * np.pi, n)
    dt = 1.0 / frame_rate
    rho = np.exp(-1.0 / corr_frames)
    kick = np.sqrt(1 - rho * rho)
    ut = dv(r0) * rng.standard_normal(n)
    ur = 0.1 * dv(r0) * rng.standard_normal(n)
    n_layers = int(row_of.max()) + 1 if layered else int(np.ceil((R_o - R_i) / d))
    jitter = np.zeros(n)  # a layered grain's offset from its row
    if rattle is None:
        cage = np.minimum(0.05 * d, 0.1 * dv(r0) * corr_frames / frame_rate)
    else:
        cage = np.full(n, rattle * d)
    if layered:
        jitter = cage * rng.standard_normal(n)  # the rattle's steady state from the start
    # each layer's shared part, unit variance (drawn only where asked: the same seed
    # gives the same independent fluctuations as before)
    common = rng.standard_normal(n_layers) if shared else np.zeros(n_layers)
    own, share = np.sqrt(1.0 - shared), np.sqrt(shared)
    r = r0.copy()
    radii = np.empty((frames, n))
    xs = np.empty((frames, n))
    ys = np.empty((frames, n))
    for t in range(frames):
        radii[t] = r
        xs[t] = centre[0] + r * np.cos(theta) / pixel_size
        ys[t] = centre[1] + r * np.sin(theta) / pixel_size
        s = dv(r)
        ut = rho * ut + kick * s * rng.standard_normal(n)
        u_t = ut
        if shared:
            common = rho * common + kick * rng.standard_normal(n_layers)
            layer = row_of if layered else np.minimum(((r - R_i) / d).astype(int), n_layers - 1)
            u_t = own * ut + share * s * common[layer]
        theta = theta + (v(r) + u_t) / r * dt
        if layered:
            jitter = rho * jitter + kick * cage * rng.standard_normal(n)
            r = np.clip(r0 + jitter, R_i + d / 2, R_o - d / 2)
        else:
            ur = rho * ur + kick * 0.1 * s * rng.standard_normal(n)
            r = np.clip(r + ur * dt, R_i + d / 2, R_o - d / 2)
    frame = np.repeat(np.arange(frames), n)
    particle = np.tile(np.arange(n), frames)
    x = xs.ravel() + noise_px * rng.standard_normal(frame.size)
    y = ys.ravel() + noise_px * rng.standard_normal(frame.size)
    keep = rng.random(frame.size) >= missing
    if field is not None:
        x0, x1, y0, y1 = field
        keep &= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    df = pd.DataFrame(
        {"frame": frame[keep], "x": x[keep], "y": y[keep], "particle": particle[keep]}
    )
    return SimulatedTracks(df, v, dv, phi, noise_px * pixel_size, centre, area, radii)
