"""Model specs: ``models/*.toml`` read and validated, every problem reported at once."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

MODELS = Path(__file__).resolve().parent.parent / "models"
DEFAULT_MODEL = MODELS / "cooperative.toml"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LogNormalPrior(_Strict):
    """Lognormal prior given by its median and log-scale sigma."""

    median: float = Field(gt=0)
    sigma: float = Field(gt=0)
    why: str = Field(min_length=1)


class ScalePrior(_Strict):
    """Half-normal prior given by its scale."""

    scale: float = Field(gt=0)
    why: str = Field(min_length=1)


class RelativePrior(_Strict):
    """Lognormal prior about a measured value, given by its log-scale sigma."""

    sigma: float = Field(gt=0)
    why: str = Field(min_length=1)


class UniformPrior(_Strict):
    """Uniform prior on [low, high]."""

    low: float
    high: float
    why: str = Field(min_length=1)


class Priors(_Strict):
    """Priors of the model (see ``models/cooperative.toml`` for their reasons)."""

    mu_s: LogNormalPrior
    A: LogNormalPrior
    b: LogNormalPrior
    wall_ratio: LogNormalPrior
    P: RelativePrior
    tau0_over_P: ScalePrior
    r0_over_d: LogNormalPrior
    g_i_d_over_U: LogNormalPrior
    g_o_d_over_U: LogNormalPrior
    phi_i: UniformPrior
    phi0: RelativePrior


class Boundary(_Strict):
    """Boundary-fluidity mode at each wall."""

    inner: Literal["latent", "zero_flux", "fixed"] = "latent"
    outer: Literal["latent", "zero_flux", "fixed"] = "latent"


class Solver(_Strict):
    """Resolution of the forward solve."""

    cells_per_grain: int = Field(default=8, ge=4, le=200)


class Sampler(_Strict):
    """NUTS settings that belong to the model (its geometry), not to a run."""

    adaptation: Literal["diag", "draw_diag", "low_rank"] = "low_rank"
    target_accept: float = Field(default=0.9, gt=0.5, lt=1.0)


class Likelihood(_Strict):
    """Speed likelihood settings."""

    extra_log_sd: float = Field(default=0.1, gt=0)
    floor_log_sd: float = Field(default=1.0, gt=0)


class ModelSpec(_Strict):
    """A validated model spec."""

    name: str
    rheology: Literal["cooperative", "local"] = "cooperative"
    boundary: Boundary = Boundary()
    solver: Solver = Solver()
    sampler: Sampler = Sampler()
    likelihood: Likelihood = Likelihood()
    priors: Priors
    source: str = ""


class SpecError(ValueError):
    """A model spec that cannot be used; the message lists every problem."""


def _location(loc: tuple) -> str:
    return ".".join(str(part) for part in loc) or "(top level)"


def parse_spec(text: str, source: str = "<string>") -> ModelSpec:
    """Parse and validate a spec from TOML text.

    Parameters
    ----------
    text : str
        TOML text.
    source : str
        Name used in error messages.

    Returns
    -------
    ModelSpec

    Raises
    ------
    SpecError
        Listing every problem as ``source: field: message``.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{source}: not valid TOML: {exc}") from None
    try:
        return ModelSpec(**data, source=text)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = "unknown key (a typo?)"
            lines.append(f"{source}: {_location(err['loc'])}: {msg}")
        raise SpecError("\n".join(lines)) from None


def load_spec(path: Path | str = DEFAULT_MODEL) -> ModelSpec:
    """Read and validate a model spec file.

    Parameters
    ----------
    path : path
        TOML file (default ``models/cooperative.toml``).

    Returns
    -------
    ModelSpec
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SpecError(f"{path}: cannot read model spec: {exc.strerror}") from None
    return parse_spec(text, str(path))
