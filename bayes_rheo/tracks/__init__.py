"""From particle tracks to a dataset: positions per frame to ring profiles of v, dv and phi.

``bayes-rheo profiles`` runs :func:`dataset_from_tracks` (:mod:`.profile`, which assembles
the profile from :mod:`.positions`, :mod:`.centre`, :mod:`.rings`, :mod:`.blocks`,
:mod:`.noise`, :mod:`.speeds` and :mod:`.packing`), the cell file (:mod:`.cell`) and a
track simulator for tests and examples (:mod:`.simulate`).
"""

from bayes_rheo.tracks.cell import Cell, TracksError, load_cell
from bayes_rheo.tracks.centre import fit_centre
from bayes_rheo.tracks.packing import ring_overlap
from bayes_rheo.tracks.positions import check_tracks, link, load_tracks
from bayes_rheo.tracks.profile import Profiles, dataset_from_tracks, make_profiles, write_profiles
from bayes_rheo.tracks.rings import edges_between_layers, ring_edges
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
