"""Particle positions per frame to a dataset's ring profiles (``bayes-rheo profiles``).

The steps, each with the physics it rests on:

1. **Read** a table of positions, ``frame, x, y`` and optionally ``particle`` (trackpy's
   DataFrame, as CSV or Parquet). Without ``particle`` the positions are linked into
   tracks by ``trackpy.link`` with a search radius of ``search_range`` grain diameters.
2. **Centre**: given, or fitted (``centre = "fit"``) as the point about which every
   track keeps its radius: grains in a Couette cell move on circles.
3. **Displacements**: between consecutive detections of a grain (gaps up to
   ``memory`` frames), the tangential speed ``u = r_mid dtheta / dt``, signed so that the
   grains next to the inner wall move forward (the sense is measured and reported).
4. **Rings** of ``ring_width`` grain diameters, the first centred on the layer of grains
   touching the inner wall (centres at R_i + d/2), so that no edge splits it; where the
   grains order into layers further in (their radial density has gaps), an edge inside
   a layer moves into the gap beside it. Per ring:
   a sample's ring is read from its grain's radius averaged over 11 frames (positional
   noise does not move grains between rings); ``v`` the mean of ``u`` over every
   grain-frame sample weighted by its duration (its absolute value: the likelihood
   models the measured speed as ``|v + tracking noise|``), at the radius where the
   ring's local exponential profile takes that mean; ``v_se`` from **block averages**
   over time, each ring's blocks four integrated autocorrelation times of its ring-mean
   series long (the positional noise's share of its autocovariance taken out, Geyer's
   initial positive sequence; where the noise hides the fluctuations, the median ring's;
   the longest is ``block_frames``), with the positional noise counted once per track
   piece (it telescopes) and the profile's curvature across the ring added; ``dv`` the
   spread of the one-frame ``u`` about the local mean with the positional noise's share
   taken out; ``phi`` the grains' area over the ring's area in the field of view, each
   grain's area (a disk) shared among the rings it overlaps, counting a grain through
   its missed frames, its error the time blocks' and, in quadrature, the ring's sampling
   of the packing (phi / sqrt(N) for N grains in view).
5. **Tracking floor**: the positional noise sigma from the radial displacements of the
   slowest ring at lags 1 and 2 (``sigma^2 = (4 MSD_1 - MSD_2) / 6`` removes a steady
   motion), and from it the speed a ring of grains at rest would show: its mean's
   noise is ``sqrt(2 K) sigma f / N`` for N samples in K track pieces (the
   displacements of one piece telescope). The floor is the median over the rings.

Rings with fewer than ``min_samples`` samples or ``min_blocks`` time blocks are dropped
with a message that says how many and why.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np
import pandas as pd

from bayes_rheo.io import datasets
from bayes_rheo.tracks.cell import Cell, TracksError

REQUIRED = ("frame", "x", "y")
#: Positions outside the annulus beyond this fraction mean a wrong centre or scale.
OUTSIDE_MAX = 0.01
#: A ring speed this many times the wall speed means pixels read as metres.
FAST_FACTOR = 10.0
#: Blocks are this many integrated autocorrelation times long.
BLOCK_TAUS = 4.0


@dataclass
class Profiles:
    """What :func:`make_profiles` found.

    Attributes
    ----------
    table : pandas.DataFrame
        ``r, v, v_se, dv, dv_se`` and, with ``grain_area``, ``phi, phi_se`` [SI].
    tracking : dict
        The meta.toml ``[tracking]`` table: floor, positional noise, frames, block length.
    centre : tuple of float
        The cell's centre in the tracks' units (given or fitted).
    messages : list of str
        What was dropped or decided, and why (printed by the CLI).
    samples : pandas.DataFrame
        The displacement samples (``r, u, ring, frame``), for figures and tests.
    edges : numpy.ndarray
        The rings' edges [m]: ``ring_width`` apart from ``ring_start``, except where an
        edge was moved out of a layer of grains (:func:`edges_between_layers`).
    """

    table: pd.DataFrame
    tracking: dict
    centre: tuple[float, float]
    messages: list[str] = field(default_factory=list)
    samples: pd.DataFrame | None = None
    edges: np.ndarray | None = None


# --------------------------------------------------------------------------- reading


def load_tracks(path: Path | str) -> pd.DataFrame:
    """Read a positions table (CSV, or Parquet for ``.parquet`` / ``.pq``) and check it.

    Raises
    ------
    TracksError
        Naming the file and the column or row: a missing column, NaN or non-numeric
        values, non-integer frames, frames out of order, a grain seen twice in a frame.
    """
    path = Path(path)
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        else:
            df = pd.read_csv(path)
    except FileNotFoundError:
        raise TracksError(f"{path}: no such file") from None
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise TracksError(f"{path}: cannot read as a table of positions: {exc}") from None
    return check_tracks(df, str(path))


def check_tracks(df: pd.DataFrame, source: str = "tracks") -> pd.DataFrame:
    """Check a positions DataFrame; return ``frame, x, y[, particle]`` as numbers.

    Rows are numbered as in a CSV file (the header is row 1).
    """
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise TracksError(
            f"{source}: header: missing column(s) {', '.join(missing)}; expected frame, x, "
            "y and optionally particle (trackpy's columns), found "
            + ", ".join(map(str, df.columns))
        )
    columns = [*REQUIRED, *(["particle"] if "particle" in df.columns else [])]
    out = pd.DataFrame(index=df.index)
    problems = []
    for c in columns:
        values = pd.to_numeric(df[c], errors="coerce")
        bad = np.flatnonzero(values.isna().to_numpy())
        if bad.size:
            rows = ", ".join(str(i + 2) for i in bad[:5]) + (" ..." if bad.size > 5 else "")
            problems.append(
                f"{source}: column {c}: {bad.size} empty, NaN or non-numeric value(s), "
                f"row(s) {rows}; expected a number in every row"
            )
        out[c] = values
    if problems:
        raise TracksError("\n".join(problems))
    for c in ("frame", "particle"):
        if c in out and not np.all(out[c] == np.round(out[c])):
            i = int(np.flatnonzero(out[c] != np.round(out[c]))[0])
            raise TracksError(
                f"{source}: row {i + 2}, column {c}: {out[c].iloc[i]!r} is not a whole "
                "number; expected integer frame numbers and particle ids"
            )
    frame = out["frame"].to_numpy()
    back = np.flatnonzero(np.diff(frame) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise TracksError(
            f"{source}: row {i + 2}, column frame: frame {int(frame[i])} after frame "
            f"{int(frame[i - 1])}: frames out of order; expected rows sorted by frame "
            "(as trackpy writes them)"
        )
    out["frame"] = out["frame"].astype(np.int64)
    if "particle" in out:
        out["particle"] = out["particle"].astype(np.int64)
        dup = out.duplicated(["frame", "particle"]).to_numpy()
        if dup.any():
            i = int(np.flatnonzero(dup)[0])
            raise TracksError(
                f"{source}: row {i + 2}: particle {out['particle'].iloc[i]} appears twice "
                f"in frame {out['frame'].iloc[i]}; expected one position per grain and frame"
            )
    if len(out) == 0:
        raise TracksError(f"{source}: no rows; expected positions per frame")
    return out.reset_index(drop=True)


def link(df: pd.DataFrame, cell: Cell) -> pd.DataFrame:
    """Link positions without identities into tracks with ``trackpy.link``.

    The search radius is ``search_range`` grain diameters; the inner wall's
    displacement per frame must stay inside it, or the links would be guesses.
    """
    import trackpy

    per_frame = cell.wall_speed / cell.tracks.frame_rate
    radius = cell.tracks.search_range * cell.d
    if per_frame > radius:
        raise TracksError(
            f"{cell.path}: tracks.frame_rate: the inner wall moves {per_frame / cell.d:.2g} "
            f"grain diameters per frame, more than the linking radius search_range = "
            f"{cell.tracks.search_range:g} d: the grains cannot be linked reliably; expected "
            "tracks with a particle column, or a frame rate giving under "
            f"{cell.tracks.search_range:g} d per frame"
        )
    trackpy.quiet()
    with warnings.catch_warnings():
        # trackpy 0.7 calls pandas APIs that pandas 3 deprecates; nothing for a user to do
        warnings.filterwarnings("ignore", module=r"trackpy(\.|$)")
        linked = trackpy.link(
            df[["frame", "x", "y"]].copy(),
            search_range=radius / cell.metres_per_unit,
            memory=cell.tracks.memory,
        )
    return linked.sort_values(["frame", "particle"]).reset_index(drop=True)


# --------------------------------------------------------------------------- centre


def fit_centre(df: pd.DataFrame, start: tuple[float, float] | None = None) -> tuple[float, float]:
    """Find the point about which every track keeps its radius (least squares, x, y units).

    Uses the tracks with at least 10 detections; starts from the circle through all
    positions (an algebraic fit), which is the centre when the field sees whole rings
    and close to it for an arc.
    """
    from scipy.optimize import least_squares

    residuals, x, y, _ = _radius_residuals(df)
    if start is None:
        # Kasa fit: x^2 + y^2 = 2 a x + 2 b y + c
        M = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
        a, b, _ = np.linalg.lstsq(M, x**2 + y**2, rcond=None)[0]
        start = (a, b)
    sol = least_squares(residuals, np.asarray(start, float), x_scale="jac")
    return float(sol.x[0]), float(sol.x[1])


def _radius_residuals(df: pd.DataFrame):
    """Each track's radii about a centre ``c`` less their mean: ``residuals(c)``.

    Uses the tracks with at least 10 detections (at least 3 of them); also returns their
    positions x, y and how many tracks they are.
    """
    counts = df["particle"].map(df["particle"].value_counts())
    use = df[counts >= 10]
    if use["particle"].nunique() < 3:
        raise TracksError(
            "tracks: centre = 'fit' needs at least 3 grains tracked over 10 frames or more"
        )
    x, y = use["x"].to_numpy(float), use["y"].to_numpy(float)
    codes, _ = pd.factorize(use["particle"])
    n = np.bincount(codes)

    def residuals(c):
        r = np.hypot(x - c[0], y - c[1])
        mean = np.bincount(codes, r) / n
        return r - mean[codes]

    return residuals, x, y, n.size


# --------------------------------------------------------------------------- profiles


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


def make_profiles(df: pd.DataFrame, cell: Cell, *, linked: bool) -> Profiles:
    """Ring profiles of v, dv and phi, and the tracking floor, from linked tracks.

    ``df`` has ``frame, x, y, particle`` (identities given or from :func:`link`). The
    stages: positions about the cell's centre (:func:`_polar_positions`), displacement
    samples in rings (:func:`_ring_samples`), the positional noise
    (:func:`_noise_estimate`), each ring's block length (:func:`_block_lengths`), each
    ring's mean speed and its error (:func:`_ring_speeds`), then the ring's radius,
    delta_v and phi (:func:`_finish_rings`).
    """
    messages: list[str] = []
    d, centre = _polar_positions(df, cell, messages)
    samples, edges = _ring_samples(d, cell, messages)
    f = d["frame"].to_numpy()
    n_frames = int(f.max() - f.min() + 1)
    noise = _noise_estimate(d, samples, cell, messages)
    block_of, tau_of = _block_lengths(samples, cell, noise.sigma)
    samples["block"] = (samples["frame"] - f.min()) // samples["ring"].map(block_of).fillna(
        n_frames
    ).astype(int)
    # phi: a grain counts in every frame of its track, missed frames included
    phi_of = None
    if cell.tracks.grain_area is not None:
        phi_of = _packing(d, edges, block_of, f.min(), cell, centre, cell.metres_per_unit)
    rings = _ring_speeds(samples, len(edges) - 1, n_frames, block_of, tau_of, noise, cell)
    table = _finish_rings(rings, noise, phi_of, cell, messages)
    floor = float(np.median([ring.floor for ring in rings.kept]))
    tracking = {
        "floor": floor,
        "positional_noise": noise.sigma,
        "frame_rate": cell.tracks.frame_rate,
        "frames": n_frames,
        "block_frames": max(block_of[ring.ring] for ring in rings.kept),
        "ring_width": cell.profile.ring_width * cell.d,
        "ring_start": float(edges[0]),
        "linked": linked,
    }
    return Profiles(table, tracking, centre, messages, samples, edges)


def _polar_positions(df: pd.DataFrame, cell: Cell, messages: list[str]):
    """Positions about the cell's centre in metres, those outside the annulus dropped.

    Returns the table ``particle, frame, r, theta`` sorted by particle and frame, and
    the centre (in the tracks' units).
    """
    tr, metres = cell.tracks, cell.metres_per_unit
    if tr.centre == "fit":
        centre = fit_centre(df)
        messages.append(f"centre fitted from the tracks: ({centre[0]:.6g}, {centre[1]:.6g})")
    else:
        centre = (float(tr.centre[0]), float(tr.centre[1]))
    if tr.field is None:
        # without a field of view the camera must see the whole annulus, centre included
        xs, ys = df["x"].to_numpy(float), df["y"].to_numpy(float)
        if not (xs.min() < centre[0] < xs.max() and ys.min() < centre[1] < ys.max()):
            raise TracksError(
                f"{cell.path}: tracks.centre: ({centre[0]:.6g}, {centre[1]:.6g}) lies "
                f"outside the positions (x {xs.min():.6g} to {xs.max():.6g}, y "
                f"{ys.min():.6g} to {ys.max():.6g}); expected the centre in the tracks' "
                "units, or tracks.field set when the camera sees only part of the cell"
            )
    X = (df["x"].to_numpy(float) - centre[0]) * metres
    Y = (df["y"].to_numpy(float) - centre[1]) * metres
    r = np.hypot(X, Y)
    outside = (r < cell.R_i) | (r > cell.R_o)
    if outside.mean() > OUTSIDE_MAX:
        raise TracksError(_outside_message(cell, r, outside, centre))
    if tr.centre != "fit":
        _check_centre(df, centre, cell)
    if outside.any():
        messages.append(
            f"dropped {int(outside.sum())} of {len(r)} positions outside the annulus "
            f"(R_i to R_o about the centre; {outside.mean():.2%})"
        )
    keep = ~outside
    d = pd.DataFrame(
        {
            "particle": df["particle"].to_numpy()[keep],
            "frame": df["frame"].to_numpy()[keep],
            "r": r[keep],
            "theta": np.arctan2(Y, X)[keep],
        }
    ).sort_values(["particle", "frame"], kind="stable")
    return d, centre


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


@dataclass(frozen=True)
class _Noise:
    """The positional noise [m], its variance's standard error, and whether it is a bound.

    ``bounds_only``: a rattle mixed into the estimate makes it an upper bound, safe to
    add (the floor), not to subtract (from the block variance, or from the speeds'
    variance for delta_v).
    """

    sigma: float
    sigma2_se: float
    bounds_only: bool


def _noise_estimate(d: pd.DataFrame, samples: pd.DataFrame, cell: Cell, messages) -> _Noise:
    """Return the positional noise: given, or from the slowest ring's radial displacements."""
    tr = cell.tracks
    # positional noise from the slowest ring's radial displacements at lags 1 and 2
    sigma, sigma2_se, steady = _positional_noise(d, samples)
    if tr.positional_noise is not None:
        messages.append(
            f"positional noise {tr.positional_noise:.3g} m as given (tracks.positional_noise); "
            f"the radial displacements would say {sigma:.3g} m"
        )
        sigma, sigma2_se = tr.positional_noise, 0.0
    bounds_only = tr.positional_noise is None and not steady
    if bounds_only:
        messages.append(
            f"positional noise {sigma:.3g} m is uncertain: the slowest ring's radial "
            "displacements at lags 1, 2 and 4 are not detection noise plus a steady motion "
            "(grains rattling at the frame scale look like noise); it is taken as an upper "
            "bound, so the floor and v_se may be large and delta_v is left out; give "
            "tracks.positional_noise if it is measured on grains at rest or a fixed marker"
        )
    return _Noise(sigma, sigma2_se, bounds_only)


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


def _outside_message(cell: Cell, r: np.ndarray, outside: np.ndarray, centre) -> str:
    """Say why grains lie outside the annulus: the scale, if rescaling puts them inside.

    A pixel size off by a factor (or pixels read as metres, ``pixel_size = "m"``) moves
    every radius by that factor about the centre: if one factor puts all but
    ``OUTSIDE_MAX`` of the positions between the walls, the scale is named and the
    pixel size that would do given; otherwise the centre is.
    """
    tr = cell.tracks
    where = (
        f"{int(outside.sum())} of {len(r)} positions ({outside.mean():.0%}) lie outside "
        f"the annulus R_i = {cell.R_i:g} m to R_o = {cell.R_o:g} m about the centre "
        f"({centre[0]:.6g}, {centre[1]:.6g}); radii span {r.min():.3g} to {r.max():.3g} m"
    )
    lo, hi = np.quantile(r, [OUTSIDE_MAX / 2, 1 - OUTSIDE_MAX / 2])
    if hi > 0 and lo > 0 and hi / lo <= cell.R_o / cell.R_i:
        # the factors that put the spread inside [R_i, R_o]
        k_lo, k_hi = cell.R_i / lo, cell.R_o / hi
        if not (k_lo <= 1.25 and k_hi >= 0.8):
            m = cell.metres_per_unit
            fits = f"{m * k_lo:.3g} to {m * k_hi:.3g} m per pixel"
            return (
                f"{cell.path}: tracks.pixel_size: {where}. Scaled by {k_lo:.3g} to "
                f"{k_hi:.3g} they would all lie between the walls: "
                + (
                    f'are the positions in pixels? pixel_size is "m"; {fits} would fit'
                    if tr.pixel_size == "m"
                    else f"is pixel_size ({tr.pixel_size} m per unit) off? {fits} would fit"
                )
            )
    return (
        f"{cell.path}: tracks.centre: {where}: expected the centre and pixel_size "
        f"({tr.pixel_size}) to put every grain between the walls"
    )


#: A sample's ring is read from its grain's radius averaged over this many frames each side.
RING_SMOOTHING_FRAMES = 5


#: A grain moves to the next ring once past the edge by this many grain diameters.
RING_HYSTERESIS_D = 0.1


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


#: The radial density of grains is smoothed over this many grain diameters (an sd).
LAYER_SMOOTHING_D = 0.05
#: A gap between layers is this many grain diameters either side of its least dense point.
LAYER_GAP_D = 0.1
#: ... and holds so few grains that a packing without layers would leave it this rarely.
LAYER_GAP_CHANCE = 1e-4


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


#: Chance that a ring seen all round shows an empty arc as wide as the check's.
ARC_FALSE_ALARM = 1e-4
#: A given centre this many grain diameters from the tracks' own is named wrong.
CENTRE_TOLERANCE_D = 0.1
#: The given centre is checked on the tracks of this many grains, at most this many
#: of their detections.
CENTRE_CHECK_GRAINS = 500
CENTRE_CHECK_POSITIONS = 50_000
#: Misfit increase (in units of the noise variance; chi-square, 2 dof) the tracks
#: must show at the given centre before it is refused.
CENTRE_CHI2 = 50.0


def _check_centre(df: pd.DataFrame, centre, cell: Cell) -> None:
    """Raise if the tracks circle about a point other than the given centre.

    A centre off by ``e`` moves every grain's radius by up to ``e`` over its orbit,
    smearing the rings (and emptying arcs of those near a wall): beyond
    ``CENTRE_TOLERANCE_D`` grain diameters the given centre is refused, with the one
    the tracks of ``CENTRE_CHECK_GRAINS`` grains that travel a grain diameter or more
    circle about (grains at rest say nothing and leave the given centre standing).
    """
    # only tracks that travel a grain diameter or more say where they circle
    g = df.groupby("particle")
    span = np.hypot(g["x"].max() - g["x"].min(), g["y"].max() - g["y"].min())
    moving = span.index[span.to_numpy() * cell.metres_per_unit >= cell.d]
    if moving.size < 10:
        return
    ids = np.sort(moving.to_numpy())[:CENTRE_CHECK_GRAINS]
    part = df[df["particle"].isin(ids)]
    # every k-th detection of those tracks: a circle needs far fewer than a record has
    step = max(1, len(part) // CENTRE_CHECK_POSITIONS)
    part = part.iloc[::step]
    try:
        fitted = fit_centre(part, start=centre)
    except TracksError:
        return
    off = math.hypot(fitted[0] - centre[0], fitted[1] - centre[1])
    # the tracks must decide: the given centre's misfit beyond the fitted one's by far
    # more than the positional noise explains (grains at rest fit any centre)
    residuals, x, _, tracks = _radius_residuals(part)
    rss_fit = float(np.sum(residuals(fitted) ** 2))
    rss_given = float(np.sum(residuals(centre) ** 2))
    dof = x.size - tracks - 2
    decided = (rss_given - rss_fit) > CENTRE_CHI2 * rss_fit / max(dof, 1)
    if decided and off * cell.metres_per_unit > CENTRE_TOLERANCE_D * cell.d:
        raise TracksError(
            f"{cell.path}: tracks.centre: the tracks circle about ({fitted[0]:.6g}, "
            f"{fitted[1]:.6g}), {off:.3g} units ({off * cell.metres_per_unit / cell.d:.2g} "
            f"grain diameters) from the given ({centre[0]:.6g}, {centre[1]:.6g}), which "
            "would smear every ring by as much; expected the centre of the cell in the "
            'tracks\' units, or centre = "fit"'
        )


def _positional_noise(d: pd.DataFrame, samples: pd.DataFrame) -> tuple[float, float, bool]:
    """Positional noise [m] from radial displacements at lags 1 and 2 in the slowest ring.

    Returns sigma, the standard error of sigma^2 and whether the displacements look like
    noise plus a steady motion. ``sigma^2 = (4 MSD_1 - MSD_2) / 6`` with each mean's
    error from its squares' spread, inflated by 1.5 for the overlap of successive
    displacements (two Gaussian displacements sharing one position correlate their
    squares by 1/4). The same estimate from lags 2 and 4 must agree within five
    standard errors and 30%; where it does not, the radial motion at the frame scale
    (a rattle) is mixed into the estimate.
    """
    p = d["particle"].to_numpy()
    f = d["frame"].to_numpy()
    rr = d["r"].to_numpy()
    lag = {}
    for k in (1, 2, 4):
        same = (p[k:] == p[:-k]) & (f[k:] - f[:-k] == k)
        j = np.flatnonzero(same)
        lag[k] = pd.DataFrame({"dr2": (rr[j + k] - rr[j]) ** 2, "r": rr[j]})
    speeds = samples.groupby("ring")["u"].mean().abs()
    counts = samples.groupby("ring").size()
    candidates = speeds[counts >= 200].sort_values()
    if candidates.empty:
        candidates = speeds.sort_values()
    width = samples.groupby("ring")["r"].agg(["min", "max"])

    def estimate(a, b):
        # sigma^2 from the mean squared displacements at lags k and 2k, and its se
        s2 = (4.0 * a.mean() - b.mean()) / 6.0
        se = math.sqrt(1.5 * (16 * a.var() / len(a) + b.var() / len(b))) / 6.0
        return s2, se

    for ring in candidates.index[:3]:
        lo, hi = width.loc[ring, "min"], width.loc[ring, "max"]
        m = {k: lag[k][(lag[k]["r"] >= lo) & (lag[k]["r"] <= hi)]["dr2"] for k in lag}
        if len(m[1]) > 50 and len(m[2]) > 50:
            s2, se = estimate(m[1], m[2])
            if s2 > 0:
                steady = True
                if len(m[4]) > 50:
                    s2_far, se_far = estimate(m[2], m[4])
                    gap = abs(s2_far - s2)
                    steady = gap <= max(5.0 * math.hypot(se, se_far), 0.3 * s2)
                return float(math.sqrt(s2)), float(se), steady
    m1 = lag[1]["dr2"]
    if not len(m1):
        return 0.0, 0.0, False
    return (
        float(math.sqrt(max(m1.mean(), 0.0) / 2.0)),
        float(math.sqrt(1.5 * m1.var() / len(m1)) / 2.0),
        False,
    )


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


# --------------------------------------------------------------------------- writing


def write_profiles(out: Path | str, profiles: Profiles, cell: Cell, source: str = "") -> Path:
    """Validate the dataset and write its folder atomically; return its path.

    :func:`bayes_rheo.io.datasets.write_dataset` checks the files before writing and
    builds the folder beside ``out`` under a temporary name, then renames it into place:
    an interrupted or invalid run leaves nothing at ``out``. An existing ``out`` is an
    error (nothing is overwritten).
    """
    out = Path(out)
    name = cell.meta["dataset"]
    if out.name != name:
        raise TracksError(
            f"--out {out}: the folder must be named after the dataset, dataset = {name!r} "
            f"in {cell.path}; expected --out .../{name}"
        )
    if out.exists():
        raise TracksError(
            f"--out {out}: already exists; expected a new folder (nothing is overwritten)"
        )
    meta = dict(cell.meta)
    tracking = dict(profiles.tracking)
    if source:
        tracking["source"] = source
    meta["tracking"] = tracking
    datasets.write_dataset(out, meta, profiles.table, replace=False)
    return out


def dataset_from_tracks(
    tracks: Path | str, cell_file: Path | str, out: Path | str, say=print
) -> tuple[Path, str]:
    """``bayes-rheo profiles``: read the tracks and the cell, link, profile, write the dataset.

    ``say`` gets one line per stage as it ends (with its seconds) and every note of
    :func:`make_profiles`. Returns the folder written and a line saying what it holds.
    """
    import time

    from bayes_rheo.tracks.cell import load_cell

    cell = load_cell(cell_file)
    t = time.perf_counter()
    df = load_tracks(tracks)
    linked = "particle" not in df.columns
    say(
        f"read {len(df)} positions in {df['frame'].nunique()} frames from {tracks} "
        f"({time.perf_counter() - t:.1f} s)"
    )
    if linked:
        t = time.perf_counter()
        df = link(df, cell)
        say(
            f"linked into {df['particle'].nunique()} tracks with trackpy "
            f"(search_range {cell.tracks.search_range:g} d, memory {cell.tracks.memory}; "
            f"{time.perf_counter() - t:.1f} s)"
        )
    t = time.perf_counter()
    prof = make_profiles(df, cell, linked=linked)
    for message in prof.messages:
        say(f"note: {message}")
    written = write_profiles(out, prof, cell, source=Path(tracks).name)
    tr = prof.tracking
    return written, (
        f"wrote {written}: {len(prof.table)} rings of {tr['ring_width']:.3g} m, blocks of "
        f"{tr['block_frames']} frames, positional noise {tr['positional_noise']:.2g} m, "
        f"tracking floor {tr['floor']:.2g} m/s ({time.perf_counter() - t:.1f} s)"
    )
