"""The cell file of ``bayes-rheo profiles``: what the profile needs and the tracks cannot say.

A cell file is a dataset's ``meta.toml`` (the keys of :mod:`bayes_rheo.io.datasets`,
written into the dataset as they are: the particle type, material and shape, d, rho,
the cell's radii and wall speed, the stress measurements and slow-run mu_s) with two
more tables::

    [tracks]
    pixel_size = 1.0e-4      # m per pixel; "m" if x and y are already in metres
    frame_rate = 30.0        # frames per second
    centre = [612.0, 598.0]  # the cell's centre in the tracks' units, or "fit"
    field = [0.0, 1224.0, 0.0, 1196.0]  # optional: the camera's field of view,
                             # [x_min, x_max, y_min, y_max] in the tracks' units;
                             # without it the whole annulus must be seen
    grain_area = 5.7e-5      # optional: m^2 per grain, for phi(r) (no phi without it)
    search_range = 0.4       # optional: linking radius in grain diameters (unlinked tracks)
    memory = 3               # optional: frames a grain may vanish and be relinked
    positional_noise = 4e-6  # optional: m, the detection noise per coordinate measured on
                             # grains at rest or a fixed marker (else estimated from the
                             # radial displacements of the slowest ring)

    [profile]                # optional
    ring_width = 0.5         # in grain diameters (the paper's binning)
    min_samples = 200        # fewer grain-frame samples in a ring: the ring is dropped
    min_blocks = 10          # fewer independent time blocks: the ring is dropped

Every problem of the file is reported at once, each naming the file and the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bayes_rheo.errors import InputError
from bayes_rheo.io.datasets import check_meta_document
from bayes_rheo.io.toml_text import pydantic_problems, read_toml


class TracksError(InputError, ValueError):
    """A tracks file or cell file that cannot be used; the message lists every problem."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TracksTable(_Strict):
    """The ``[tracks]`` table: units, centre, field of view, linking."""

    pixel_size: float | Literal["m"] = Field(
        description="metres per pixel of x and y, or 'm' if they are metres"
    )
    frame_rate: float = Field(gt=0, description="frames per second")
    centre: tuple[float, float] | Literal["fit"]
    field: tuple[float, float, float, float] | None = None
    grain_area: float | None = Field(default=None, gt=0)
    search_range: float = Field(default=0.4, gt=0, le=1.0)
    memory: int = Field(default=3, ge=0)
    positional_noise: float | None = Field(
        default=None, gt=0, description="m, detection noise per coordinate, if measured"
    )


class ProfileTable(_Strict):
    """The ``[profile]`` table: ring width and the rules for dropping rings."""

    ring_width: float = Field(default=0.5, gt=0, le=5.0)
    min_samples: int = Field(default=200, ge=1)
    min_blocks: int = Field(default=10, ge=4)  # an se from B blocks: t with B - 1 dof


@dataclass(frozen=True)
class Cell:
    """A validated cell file.

    Attributes
    ----------
    path : Path
        The cell file.
    meta : dict
        The dataset's meta.toml document (everything but ``[tracks]`` and ``[profile]``).
    tracks, profile : TracksTable, ProfileTable
    R_i, R_o, d, wall_speed : float
        From the meta document [m, m, m, m/s].
    metres_per_unit : float
        Metres per unit of the tracks' x and y.
    """

    path: Path
    meta: dict[str, Any]
    tracks: TracksTable
    profile: ProfileTable
    R_i: float
    R_o: float
    d: float
    wall_speed: float

    @property
    def metres_per_unit(self) -> float:
        """Metres per unit of x and y."""
        return 1.0 if self.tracks.pixel_size == "m" else float(self.tracks.pixel_size)


def load_cell(path: Path | str) -> Cell:
    """Read and validate a cell file (see the module docstring for the format).

    Raises
    ------
    TracksError
        Listing every problem as ``file: table.key: message``.
    """
    path = Path(path)
    document = read_toml(path, TracksError)
    lines: list[str] = []
    tracks_doc = document.pop("tracks", None)
    profile_doc = document.pop("profile", {})
    tracks = profile = None
    if tracks_doc is None:
        lines.append(
            f"{path}: tracks: missing table; expected [tracks] with pixel_size, frame_rate "
            "and centre"
        )
    else:
        try:
            tracks = TracksTable(**tracks_doc)
        except ValidationError as exc:
            lines += pydantic_problems(path, exc, ("tracks",))
    try:
        profile = ProfileTable(**profile_doc)
    except ValidationError as exc:
        lines += pydantic_problems(path, exc, ("profile",))
    if "tracking" in document:
        lines.append(
            f"{path}: tracking: written with the dataset made from the tracks, not read from "
            "the cell file"
        )
    values, problems = check_meta_document(document, path)
    lines += [str(p) for p in problems]
    if lines:
        raise TracksError("\n".join(lines))
    assert tracks is not None and profile is not None
    return Cell(
        path=path,
        meta=document,
        tracks=tracks,
        profile=profile,
        R_i=values["cell.R_i"],
        R_o=values["cell.R_o"],
        d=values["d"],
        wall_speed=values["cell.wall_speed"],
    )
