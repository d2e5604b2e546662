"""Model specs: ``models/*.toml`` read and validated, every problem reported at once."""

from __future__ import annotations

import hashlib
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bayes_rheo.errors import InputError
from bayes_rheo.io.resources import shipped

MODELS = shipped("models")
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


class WallOffsetPrior(_Strict):
    """An ``auto`` inner wall that may yield: its regime's prior and a latent wall's offset.

    Such a wall (one whose measured stress and shear rate a b the prior allows would put
    at its local fluidity) has ``mu_w = mu_s + b I_w`` if local, with prior probability
    ``local_probability``, else ``mu_w = mu_s exp(delta) + b I_w``, ``delta ~ Normal(0,
    sd)``: a transitional or creeping wall whose stress is off the local rheology's. The
    regime is marginalised in the fit and drawn per posterior draw after sampling.
    """

    sd: float = Field(gt=0)
    local_probability: float = Field(gt=0, lt=1)
    why: str = Field(min_length=1)


class WallFluidityPrior(_Strict):
    """How far below its local fluidity an inner wall past yield flows: the continuous wall law.

    A wall the ``auto`` rule finds past yield has ``g_i = f g_loc(mu_w)``, so
    ``mu_w = mu_s + (b / f) I_w`` with ``I_w = mu_w g_i T`` its inertial number. With
    ``s = -log f``: local (``f = 1`` to within ``local_sd`` in log) with probability
    ``local_probability``, else transitional, ``s ~ Gamma(shape, rate)`` (the wall
    sheared less than its stress asks). The speeds pin ``I_w`` and the torque
    ``mu_w``, so the data pin the wall's own ``b / f``; b's share of it is what the
    type's bulk and other runs decide, and the fit samples ``log(b / f)`` directly.
    """

    local_probability: float = Field(gt=0, lt=1)
    local_sd: float = Field(gt=0, le=0.2)
    shape: float = Field(ge=1)
    rate: float = Field(gt=0)
    why: str = Field(min_length=1)


class GroupScales(_Strict):
    """Scales s of the shape and material effects on log mu_s, log A, log b (and log nu).

    Each group's scale sigma_g has ``E[sigma_g^2] = s^2``: half-normal with scale s
    (``hierarchy.scales = "sampled"``) or ``sigma_g^2 ~ InvGamma(5/2, 3/2 s^2)``
    (``"integrated"``, :func:`variance_prior`).
    """

    mu_s: float = Field(gt=0)
    A: float = Field(gt=0)
    b: float = Field(gt=0)
    #: the free exponent's effects (``exponent = "free"`` with a hierarchy on nu)
    nu: float | None = Field(default=None, gt=0)
    why: str = Field(min_length=1)


class Priors(_Strict):
    """Priors of the model (see ``models/cooperative.toml`` for their reasons).

    With a hierarchy, the ``mu_s``, ``A``, ``b`` priors are those of the population
    median (the intercept); ``group_scale`` sets the priors of the group scales.
    """

    mu_s: LogNormalPrior
    A: LogNormalPrior
    b: LogNormalPrior
    #: the exponent of the cooperative length where it is free (``exponent = "free"``)
    nu: LogNormalPrior | None = None
    group_scale: GroupScales | None = None
    wall_ratio: LogNormalPrior
    P: RelativePrior
    tau0_over_P: ScalePrior
    r0_over_d: LogNormalPrior
    g_i_d_over_U: LogNormalPrior
    g_o_d_over_U: LogNormalPrior
    #: inertial number of an inner wall at its local fluidity (inner "local" or "auto")
    wall_inertial_number: LogNormalPrior | None = None
    #: inner "auto": the regime of a wall that may yield (:class:`WallOffsetPrior`);
    #: without it such a wall is taken local (the results of specs before it)
    wall_offset: WallOffsetPrior | None = None
    #: inner "auto": a wall past yield at a fraction f of its local fluidity, f weighed
    #: by the fit (:class:`WallFluidityPrior`); without it (and with inner "local") f = 1
    wall_fluidity: WallFluidityPrior | None = None
    phi_i: UniformPrior
    phi0: RelativePrior


class Boundary(_Strict):
    """Boundary-fluidity mode at each wall."""

    #: inner wall only: ``local``, the wall at its local fluidity g_loc(R_i) (it carries
    #: b); ``auto``, per dataset latent where its data exclude a local wall, else local or
    #: latent as the fit weighs them (:func:`bayes_rheo.problem.observation.inner_wall_regimes`)
    inner: Literal["latent", "local", "auto", "zero_flux", "fixed"] = "latent"
    outer: Literal["latent", "zero_flux", "fixed"] = "latent"


class Solver(_Strict):
    """Resolution of the forward solve."""

    cells_per_grain: int = Field(default=8, ge=4, le=200)


class Sampler(_Strict):
    """NUTS settings that belong to the model (its geometry), not to a run."""

    adaptation: Literal["diag", "draw_diag", "low_rank"] = "low_rank"
    target_accept: float = Field(default=0.9, gt=0.5, lt=1.0)
    maxdepth: int = Field(default=10, ge=4, le=12)  # tree depth at most: 2^maxdepth - 1 steps


class Likelihood(_Strict):
    """Speed likelihood settings."""

    extra_log_sd: float = Field(default=0.1, gt=0)
    floor_log_sd: float = Field(default=1.0, gt=0)


Structure = Literal["none", "pooled", "shape", "material", "shape+material"]


class Hierarchy(_Strict):
    """How each rheology parameter varies across particle types (log scale).

    ``none``: each particle type on its own; ``pooled``: one value for all;
    ``shape``: intercept + composition-weighted shape effects; ``material``:
    intercept + material effect; ``shape+material``: both.
    """

    mu_s: Structure = "none"
    A: Structure = "none"
    b: Structure = "none"
    #: the free exponent of the cooperative length (``exponent = "free"`` only)
    nu: Structure = "none"
    #: ``integrated``: each group variance has an inverse-gamma prior and is integrated
    #: out, the zero-sum effects of the group then being multivariate Student-t (no
    #: funnel, no sigma x z ridge), and every posterior draw's group scale drawn after
    #: sampling from its exact conditional given the effects. ``sampled``: half-normal
    #: group scales sampled with the effects (``centred`` or sigma x z).
    scales: Literal["integrated", "sampled"] = "integrated"
    #: With sampled scales, parameters whose group effects are sampled centred (effect ~
    #: N(0, sigma)) rather than non-centred (sigma * z): right when the data pin every
    #: effect down, where the non-centred product makes a curved ridge.
    centred: list[Literal["mu_s", "A", "b", "nu"]] = []

    def grouped(self) -> bool:
        """Whether any parameter has group effects (and so needs group scales)."""
        return any(getattr(self, k) in ("shape", "material", "shape+material") for k in PARAMETERS)


#: The rheological parameters inferred per particle type (every module's one list).
#: A fit has the ones its spec samples: no ``A`` for the local rheology, ``nu`` only
#: with the cooperative length's exponent free.
PARAMETERS = ("mu_s", "A", "b", "nu")

#: Shape a of the inverse-gamma prior of a group variance (``hierarchy.scales =
#: "integrated"``). With ``beta = (a - 1) s^2`` an effect's marginal prior (Student-t,
#: 2a = 5 degrees of freedom) has the variance and the kurtosis (9) of the half-normal
#: scale mixture ``sigma_g ~ HalfNormal(s)`` it replaces.
VARIANCE_SHAPE = 2.5


def variance_prior(s: float) -> tuple[float, float]:
    """Shape and scale ``(a, beta)`` of ``sigma_g^2 ~ InvGamma(a, beta)`` for group scale s."""
    return VARIANCE_SHAPE, (VARIANCE_SHAPE - 1.0) * s**2


#: Rheologies with a field equation (the fluidity's, or the inertial number's): their walls
#: are conditions of it, latent, local or without flux, and they sample ``A``.
NONLOCAL = ("cooperative", "gradient")


class ModelSpec(_Strict):
    """A validated model spec."""

    name: str
    #: ``cooperative`` (Eq. 6), ``local`` (Eq. 5, no nonlocal term) or ``gradient`` (Bouzid
    #: et al. 2013, :mod:`bayes_rheo.forward.gradient`: ``A`` is its amplitude's square root)
    rheology: Literal["cooperative", "local", "gradient"] = "cooperative"
    #: the cooperative length's exponent: ``fixed`` at 1/2 (Eq. 7) or ``free``, ``xi = A
    #: d |mu - mu_s|^-nu`` with nu inferred per particle type ([priors.nu], hierarchy.nu)
    exponent: Literal["fixed", "free"] = "fixed"
    hierarchy: Hierarchy = Hierarchy()
    boundary: Boundary = Boundary()
    solver: Solver = Solver()
    sampler: Sampler = Sampler()
    likelihood: Likelihood = Likelihood()
    priors: Priors
    source: str = ""

    @property
    def nonlocal_rheology(self) -> bool:
        """Whether the rheology has a field equation, with wall conditions and an ``A``."""
        return self.rheology in NONLOCAL

    def content_hash(self) -> str:
        """Return the hash of what the spec sets [hex]: its resolved values, not its text.

        ``source`` (the TOML text, comments and all) is left out, so a comment added to a
        spec file changes neither this hash nor a result's ``result_id``, and neither do
        the free exponent's keys left unset (the hashes of specs written before them).
        """
        exclude: dict = {"source": True}
        if self.exponent == "fixed":  # the keys of the free exponent, unset: hashes as before
            exclude |= {
                "exponent": True,
                "hierarchy": {"nu": True},
                "priors": {"nu": True, "group_scale": {"nu": True}},
            }
        return hashlib.sha256(self.model_dump_json(exclude=exclude).encode()).hexdigest()

    @model_validator(mode="after")
    def _group_scales_given(self):
        if self.hierarchy.grouped() and self.priors.group_scale is None:
            raise ValueError(
                "a hierarchy with shape or material effects needs [priors.group_scale]"
            )
        if self.hierarchy.scales == "integrated" and self.hierarchy.centred:
            raise ValueError(
                "hierarchy.centred applies to sampled group scales only (hierarchy.scales = "
                '"sampled"); integrated scales leave no sigma x z product to centre'
            )
        free = self.exponent == "free"
        if free and self.rheology != "cooperative":
            raise ValueError('exponent = "free" needs rheology = "cooperative"')
        if free and self.priors.nu is None:
            raise ValueError('exponent = "free" needs [priors.nu]')
        if not free and (self.hierarchy.nu != "none" or self.priors.nu is not None):
            raise ValueError(
                'hierarchy.nu and [priors.nu] set the free exponent: they need exponent = "free"'
            )
        grouped_nu = self.hierarchy.nu in ("shape", "material", "shape+material")
        if grouped_nu and self.priors.group_scale and self.priors.group_scale.nu is None:
            raise ValueError(f'hierarchy.nu = "{self.hierarchy.nu}" needs priors.group_scale.nu')
        if self.boundary.inner in ("local", "auto") and self.priors.wall_inertial_number is None:
            raise ValueError(
                f'boundary.inner = "{self.boundary.inner}" needs [priors.wall_inertial_number]'
            )
        if self.priors.wall_fluidity is not None and self.priors.wall_offset is not None:
            raise ValueError(
                "[priors.wall_fluidity] (the continuous wall law) and [priors.wall_offset] "
                "(the two-regime mixture) are two models of one wall: give one"
            )

        return self


class SpecError(InputError, ValueError):
    """A model spec that cannot be used; the message lists every problem."""


def _location(loc: tuple) -> str:
    return ".".join(str(part) for part in loc) or "(top level)"


def _merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_toml(text: str, source: str, base_dir: Path, seen: tuple = ()) -> tuple[dict, str]:
    """TOML data of a spec with its ``base`` chain merged in, and the texts it came from."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{source}: not valid TOML: {exc}") from None
    base = data.pop("base", None)
    if base is None:
        return data, text
    if not isinstance(base, str):
        raise SpecError(f"{source}: base: expected the file name of another spec, got {base!r}")
    path = (base_dir / base).resolve()
    if path in seen:
        raise SpecError(f"{source}: base: {base} includes itself")
    try:
        base_text = path.read_text()
    except OSError as exc:
        raise SpecError(f"{source}: base: cannot read {path}: {exc.strerror}") from None
    base_data, base_sources = _read_toml(base_text, str(path), path.parent, (*seen, path))
    return _merge(base_data, data), f"{text}\n# ---- base: {base} ----\n{base_sources}"


def parse_spec(text: str, source: str = "<string>", base_dir: Path | str = MODELS) -> ModelSpec:
    """Parse and validate a spec from TOML text.

    A spec may start from another: ``base = "cooperative.toml"`` (relative to
    ``base_dir``) takes every table of that file and overrides what this one sets.

    Parameters
    ----------
    text : str
        TOML text.
    source : str
        Name used in error messages.
    base_dir : path
        Folder that ``base`` is relative to (default ``models/``).

    Returns
    -------
    ModelSpec

    Raises
    ------
    SpecError
        Listing every problem as ``source: field: message``.
    """
    data, texts = _read_toml(text, source, Path(base_dir))
    try:
        return ModelSpec(**data, source=texts)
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
    path : path or str
        TOML file (default ``models/cooperative.toml``), or the name of a shipped spec
        (``"unpooled"`` for ``models/unpooled.toml``; see ``shipped_specs()``).

    Returns
    -------
    ModelSpec
    """
    path = Path(path)
    if not path.exists() and not path.suffix and (MODELS / f"{path}.toml").is_file():
        path = MODELS / f"{path}.toml"
    try:
        text = path.read_text()
    except OSError as exc:
        raise SpecError(f"{path}: cannot read model spec: {exc.strerror}") from None
    return parse_spec(text, str(path), path.parent)


def shipped_specs() -> list[str]:
    """Names of the model specs bayes_rheo ships (``--model NAME``).

    ``models/candidates.toml`` sits beside them but is a design candidate file.
    """
    return sorted(p.stem for p in MODELS.glob("*.toml") if p.stem != "candidates")
