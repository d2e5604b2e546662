"""Candidate runs for experiment design (``bayes-rheo design --candidates FILE.toml``).

A candidate is a run a lab could do next: a particle type (one in the fit, or a new
shape x material combination the hierarchy predicts), the cell of one of the fit's
datasets (its radii, grain size and density, ring positions and measurement errors),
the confining pressure and the inner-wall speed (rate controlled, as the experiments
are). ``[[candidate]]`` entries are single runs; ``[[grid]]`` entries expand to every
combination of their lists of ``P`` and wall speeds::

    [[grid]]
    particle = "acrylic-circle"
    cell = "acrylic-circle-10kPa"       # optional: the type's first dataset
    P = [5000.0, 10000.0]               # Pa
    wall_speed_over_d = [0.1, 1.0, 10.0] # 1/s (or wall_speed = [...] in m/s)

    [[candidate]]
    label = "ps3 pentagons"              # optional
    shape = { pentagon = 1.0 }
    material = "ps3"
    cell = "vi3-7.5kPa"
    P = 7500.0
    wall_speed = 0.011                   # m/s

    [[candidate]]                        # stress controlled: the wall stress is set
    particle = "acrylic-circle"
    P = 5000.0
    wall_ratio = 1.3                     # S0 / (mu_s P) > 1: the wall yields
    wall_speed_over_d = 1.3              # optional: the cell's wall speed by default

A rate-controlled run can have more than one operating point (a creeping and a yielded
wall); :func:`bayes_rheo.problem.operating.operating_point` finds them all. A
stress-controlled run has one, its wall at its local fluidity.

Every problem in the file is reported at once, each naming the file and the entry's
field (``grid[0].P[1]: ...``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bayes_rheo.errors import InputError
from bayes_rheo.io.toml_text import pydantic_problems, read_toml


class CandidateError(InputError, ValueError):
    """A candidate file that cannot be used; the message lists every problem."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Run(_Strict):
    label: str | None = None
    particle: str | None = Field(default=None, min_length=1)
    shape: dict[str, float] | None = None
    material: str | None = Field(default=None, min_length=1)
    cell: str | None = Field(default=None, min_length=1)

    @model_validator(mode="after")
    def _one_particle(self):
        new = self.shape is not None or self.material is not None
        if self.particle is not None and new:
            raise ValueError("give either particle or shape and material, not both")
        if self.particle is None and not (self.shape and self.material):
            raise ValueError("needs particle (a type in the fit) or shape and material")
        if self.shape is not None:
            if any(w <= 0 for w in self.shape.values()):
                raise ValueError("shape: every fraction must be positive")
            if abs(sum(self.shape.values()) - 1.0) > 1e-6:
                raise ValueError("shape: the fractions must sum to 1")
        if self.particle is None and self.cell is None:
            raise ValueError("a new shape x material needs cell (a dataset of the fit)")
        return self


def _speeds_given(obj, plural: bool):
    a, b = obj.wall_speed, obj.wall_speed_over_d
    if (a is None) == (b is None):
        word = "lists" if plural else "values"
        raise ValueError(f"give one of wall_speed [m/s] or wall_speed_over_d [1/s] ({word})")
    return obj


class CandidateRun(_Run):
    """A ``[[candidate]]`` entry: one run (stress controlled with ``wall_ratio``)."""

    P: float = Field(gt=0)
    wall_speed: float | None = Field(default=None, gt=0)
    wall_speed_over_d: float | None = Field(default=None, gt=0)
    wall_ratio: float | None = Field(
        default=None,
        gt=1,
        description="S0 / (mu_s P) of a stress-controlled run; > 1, a wall that yields "
        "(a creeping run is rate controlled: give its wall speed)",
    )

    @model_validator(mode="after")
    def _speed(self):
        no_speed = self.wall_speed is None and self.wall_speed_over_d is None
        if self.wall_ratio is not None and no_speed:
            return self  # the cell's wall speed
        return _speeds_given(self, plural=False)


class CandidateGrid(_Run):
    """A ``[[grid]]`` entry: every combination of its pressures and wall speeds."""

    P: list[float] = Field(min_length=1)
    wall_speed: list[float] | None = Field(default=None, min_length=1)
    wall_speed_over_d: list[float] | None = Field(default=None, min_length=1)

    @model_validator(mode="after")
    def _speed(self):
        values = [*self.P, *(self.wall_speed or []), *(self.wall_speed_over_d or [])]
        if any(x <= 0 for x in values):
            raise ValueError("P and wall speeds must be positive")
        return _speeds_given(self, plural=True)


class CandidateFile(_Strict):
    """A candidate file."""

    candidate: list[CandidateRun] = []
    grid: list[CandidateGrid] = []

    @model_validator(mode="after")
    def _some(self):
        if not self.candidate and not self.grid:
            raise ValueError("no [[candidate]] or [[grid]] entries")
        return self


@dataclass(frozen=True)
class Candidate:
    """One run: the type (``particle``, or ``shape`` and ``material``), cell, P, speed.

    ``wall_speed`` is in m/s when ``speed_unit == "m/s"``, else in grain diameters per
    second (``"d/s"``); :func:`bayes_rheo.analysis.design.design` converts with the
    cell's grain size.
    """

    label: str
    particle: str | None
    shape: dict | None
    material: str | None
    cell: str | None
    P: float
    wall_speed: float | None  # None: the cell's (a stress-controlled run)
    speed_unit: str
    source: str = ""  # the candidate file, for error messages
    wall_ratio: float | None = None  # S0 / (mu_s P) of a stress-controlled run


def _label(run, P, speed, unit) -> str:
    who = run.particle or f"{run.material} " + "+".join(
        f"{w:g} {s}" if w != 1 else s for s, w in run.shape.items()
    )
    if speed is None:
        return run.label or f"{who}, {P / 1000:g} kPa, wall stress {run.wall_ratio:g} mu_s P"
    return run.label or f"{who}, {P / 1000:g} kPa, {speed:g} {unit}"


def load_candidates(path: Path | str) -> list[Candidate]:
    """Read and validate a candidate file (see the module docstring for the format).

    Raises
    ------
    CandidateError
        Listing every problem as ``file: entry.field: message``.
    """
    path = Path(path)
    data = read_toml(path, CandidateError)
    try:
        parsed = CandidateFile(**data)
    except ValidationError as exc:
        raise CandidateError("\n".join(pydantic_problems(path, exc))) from None
    out = []
    for run in parsed.candidate:
        unit = "m/s" if run.wall_speed is not None else "d/s"
        speed = run.wall_speed if run.wall_speed is not None else run.wall_speed_over_d
        out.append(
            Candidate(
                _label(run, run.P, speed, unit), run.particle, run.shape, run.material,
                run.cell, run.P, speed, unit, str(path), run.wall_ratio,
            )
        )  # fmt: skip
    for grid in parsed.grid:
        unit = "m/s" if grid.wall_speed is not None else "d/s"
        speeds = grid.wall_speed if grid.wall_speed is not None else grid.wall_speed_over_d
        for P in grid.P:
            for speed in speeds:
                out.append(
                    Candidate(
                        _label(grid.model_copy(update={"label": None}), P, speed, unit),
                        grid.particle, grid.shape, grid.material, grid.cell, P, speed, unit,
                        str(path),
                    )
                )  # fmt: skip
    return out
