"""From particle tracks to a dataset: positions per frame to ring profiles of v, dv and phi.

``bayes-rheo profiles TRACKS --cell CELL.toml --out DATASET_DIR`` (:mod:`.profile`), the
cell file (:mod:`.cell`) and a track simulator for tests and examples (:mod:`.simulate`).
"""

from bayes_rheo.tracks.cell import Cell, TracksError, load_cell
from bayes_rheo.tracks.profile import (
    Profiles,
    check_tracks,
    dataset_from_tracks,
    edges_between_layers,
    fit_centre,
    link,
    load_tracks,
    make_profiles,
    ring_edges,
    ring_overlap,
    write_profiles,
)
from bayes_rheo.tracks.simulate import SimulatedTracks, simulate_tracks

__all__ = [
    "Cell",
    "Profiles",
    "SimulatedTracks",
    "TracksError",
    "check_tracks",
    "dataset_from_tracks",
    "edges_between_layers",
    "fit_centre",
    "link",
    "load_cell",
    "load_tracks",
    "make_profiles",
    "ring_edges",
    "ring_overlap",
    "simulate_tracks",
    "write_profiles",
]
