"""Particle positions per frame to a dataset's ring profiles, and the dataset written.

:func:`make_profiles` runs the steps below, each in the module named, and
:func:`write_profiles` writes the dataset folder; :func:`dataset_from_tracks` does both
from the files (``bayes-rheo profiles``). The steps, each with the physics it rests on:

1. **Read** (:mod:`.positions`) a table of positions, ``frame, x, y`` and optionally
   ``particle`` (trackpy's DataFrame, as CSV or Parquet). Without ``particle`` the
   positions are linked into tracks by ``trackpy.link`` with a search radius of
   ``search_range`` grain diameters.
2. **Centre** (:mod:`.centre`): given, or fitted (``centre = "fit"``) as the point about
   which every track keeps its radius: grains in a Couette cell move on circles.
3. **Displacements** (:mod:`.rings`): between consecutive detections of a grain (gaps up to
   ``memory`` frames), the tangential speed ``u = r_mid dtheta / dt``, signed so that the
   grains next to the inner wall move forward (the sense is measured and reported).
4. **Rings** (:mod:`.rings`) of ``ring_width`` grain diameters, the first centred on the
   layer of grains touching the inner wall (centres at R_i + d/2), so that no edge splits
   it; where the grains order into layers further in (their radial density has gaps), an
   edge inside a layer moves into the gap beside it. Per ring: a sample's ring is read from
   its grain's radius averaged over 11 frames (positional noise does not move grains
   between rings); ``v`` the mean of ``u`` over every grain-frame sample weighted by its
   duration (its absolute value: the likelihood models the measured speed as
   ``|v + tracking noise|``), at the radius where the ring's local exponential profile
   takes that mean; ``v_se`` from **block averages** over time (:mod:`.blocks`), each ring's blocks
   four integrated autocorrelation times of its ring-mean series long (the positional
   noise's share of its autocovariance taken out, Geyer's initial positive sequence; where
   the noise hides the fluctuations, the median ring's; the longest is ``block_frames``),
   with the positional noise counted once per track piece (it telescopes) and the profile's
   curvature across the ring added; ``dv`` the spread of the one-frame ``u`` about the
   local mean with the positional noise's share taken out (:mod:`.speeds`); ``phi``
   (:mod:`.packing`) the grains' area over the ring's area in the field of view, each
   grain's area (a disk) shared among the rings it overlaps, counting a grain through its
   missed frames, its error the time blocks' and, in quadrature, the ring's sampling of the
   packing (phi / sqrt(N) for N grains in view).
5. **Tracking floor**: the positional noise sigma (:mod:`.noise`) from the radial
   displacements of the slowest ring at lags 1 and 2 (``sigma^2 = (4 MSD_1 - MSD_2) / 6``
   removes a steady motion), and from it the speed a ring of grains at rest would show: its
   mean's noise is ``sqrt(2 K) sigma f / N`` for N samples in K track pieces (the
   displacements of one piece telescope). The floor is the median over the rings.

Rings with fewer than ``min_samples`` samples or ``min_blocks`` time blocks are dropped
with a message that says how many and why.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_rheo.io import datasets
from bayes_rheo.tracks.blocks import _block_lengths
from bayes_rheo.tracks.cell import Cell, TracksError
from bayes_rheo.tracks.centre import _polar_positions
from bayes_rheo.tracks.noise import _noise_estimate
from bayes_rheo.tracks.packing import _packing
from bayes_rheo.tracks.positions import link, load_tracks
from bayes_rheo.tracks.rings import _ring_samples
from bayes_rheo.tracks.speeds import _finish_rings, _ring_speeds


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
        edge was moved out of a layer of grains (:func:`.rings.edges_between_layers`).
    """

    table: pd.DataFrame
    tracking: dict
    centre: tuple[float, float]
    messages: list[str] = field(default_factory=list)
    samples: pd.DataFrame | None = None
    edges: np.ndarray | None = None


def make_profiles(df: pd.DataFrame, cell: Cell, *, linked: bool) -> Profiles:
    """Ring profiles of v, dv and phi, and the tracking floor, from linked tracks.

    ``df`` has ``frame, x, y, particle`` (identities given or from :func:`.positions.link`). The
    stages: positions about the cell's centre (:func:`.centre._polar_positions`),
    displacement samples in rings (:func:`.rings._ring_samples`), the positional noise
    (:func:`.noise._noise_estimate`), each ring's block length
    (:func:`.blocks._block_lengths`), each ring's mean speed and its error
    (:func:`.speeds._ring_speeds`), then the ring's radius, delta_v and phi
    (:func:`.speeds._finish_rings`).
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
            f"dataset folder {out}: the folder must be named after the dataset, dataset = "
            f"{name!r} in {cell.path}; expected a folder .../{name}"
        )
    if out.exists():
        raise TracksError(
            f"dataset folder {out}: already exists; expected a new folder (nothing is overwritten)"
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
