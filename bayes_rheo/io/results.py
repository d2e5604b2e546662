"""Result files: write atomically, read back, and the facts every reader needs.

A result is the xarray DataTree :func:`bayes_rheo.inference.fit.fit` returns; this
module reads and writes it without importing the sampler. Its attrs follow one schema
(:class:`ResultAttrs`): the package version, the model spec (JSON), the content hash
of the data, the seed and the wall time. The data themselves are its ``datasets``
group (each dataset's ``meta.toml`` and ``profiles.csv``, the bytes that were fitted,
as text, so a result file is self-contained). Readers hold a result as a
:class:`StoredResult`: its spec, its datasets (validated from the stored bytes), its
particle types; and ask whether a file is a fit of given data with a given spec through
:func:`is_fit_of`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import tomllib
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import xarray as xr
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bayes_rheo.errors import ResultError
from bayes_rheo.io._atomic import atomic_path, file_mode
from bayes_rheo.io.datasets import Dataset, dataset_from_files, files_hash
from bayes_rheo.io.spec import ModelSpec, SpecError


class ResultAttrs(BaseModel):
    """The attrs every result written by ``bayes-rheo fit`` carries (others are kept)."""

    model_config = ConfigDict(extra="allow")

    bayes_rheo_version: str
    model_spec: str = Field(description="the resolved model spec, as JSON")
    model_name: str
    data_hash: str = Field(pattern=r"^[0-9a-f]{64}$")
    datasets: str | None = Field(
        default=None,
        description="results written before the 'datasets' group: {name: {file: text}} as JSON",
    )
    seed: int
    wall_time_s: float

    @property
    def result_id(self) -> str:
        """Identity of what was fitted: the spec's values, the data and the package version.

        The spec counts by what it sets (:meth:`ModelSpec.content_hash`), not by its
        text: a comment in the spec file leaves the id as it was.
        """
        digest = hashlib.sha256()
        for part in (self.spec.content_hash(), self.data_hash, self.bayes_rheo_version):
            digest.update(part.encode())
        return digest.hexdigest()[:16]

    @cached_property
    def spec(self) -> ModelSpec:
        """The model spec the result was fitted with."""
        return _spec_of(self.model_spec)


def _spec_of(text: str, source: str = "result") -> ModelSpec:
    try:
        return ModelSpec.model_validate_json(text)
    except ValidationError as exc:
        raise SpecError(f"{source}: model_spec is not a valid spec: {exc}") from None


def result_attrs(dt: xr.DataTree, source: str = "result") -> ResultAttrs:
    """Validate a result's attrs; a :class:`ResultError` names every bad field."""
    try:
        return ResultAttrs.model_validate(dict(dt.attrs))
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or 'attrs'}: {e['msg']}" for e in exc.errors()
        )
        raise ResultError(f"{source}: not a result of a bayes_rheo fit ({problems})") from None


#: The files of a dataset a result stores, and their variables in its ``datasets`` group.
STORED_FILES = {"meta.toml": "meta_toml", "profiles.csv": "profiles_csv"}


def datasets_group(datasets: Sequence[Dataset]) -> xr.Dataset:
    """Return the ``datasets`` group of a result: each dataset's files as text, on ``dataset``.

    The data a result was fitted to travel with it, so that every reader (summary,
    compare, plots) works from the file alone; :func:`stored_datasets` gives them back.
    The text is the bytes that were validated and fitted, decoded as they are (line
    endings and all), so the stored files hash to the result's ``data_hash`` even when
    the folder has changed since.
    """
    variables = {
        var: ("dataset", np.array([ds.files[file].decode("utf-8") for ds in datasets], object))
        for file, var in STORED_FILES.items()
    }
    return xr.Dataset(variables, coords={"dataset": [ds.name for ds in datasets]})


def stored_files(dt: xr.DataTree) -> dict[str, dict[str, str]]:
    """``{dataset: {file: text}}`` of the datasets stored in a result (empty if none).

    From the ``datasets`` group, or from the JSON attr of results written before it.
    """
    if "datasets" in dt.children:
        group = dt["datasets"].to_dataset()
        return {
            str(name): {file: str(group[var].values[i]) for file, var in STORED_FILES.items()}
            for i, name in enumerate(group["dataset"].values)
        }
    return json.loads(dt.attrs.get("datasets") or "{}")


def stored_metas(dt: xr.DataTree) -> dict[str, dict]:
    """Each stored dataset's parsed ``meta.toml``, by dataset name."""
    return {name: tomllib.loads(files["meta.toml"]) for name, files in stored_files(dt).items()}


def stored_datasets(dt: xr.DataTree, source: str = "result") -> list[Dataset]:
    """Return the datasets stored in a result, validated from their stored bytes.

    Each is named ``{source}/{dataset}`` in messages and in its ``path``; nothing is
    written to disk.
    """
    return [
        dataset_from_files(
            Path(source) / name, {file: text.encode("utf-8") for file, text in files.items()}
        )
        for name, files in stored_files(dt).items()
    ]


def is_fit_of(dt: xr.DataTree, datasets: Sequence[Dataset], spec: ModelSpec) -> bool:
    """Whether ``dt`` is a fit of exactly these data with this spec's values."""
    try:
        fitted = ResultAttrs.model_validate(dict(dt.attrs)).spec
    except (ValidationError, SpecError):
        return False
    return (
        dt.attrs.get("data_hash") == data_hash(datasets)
        and fitted.content_hash() == spec.content_hash()
    )


def data_hash(datasets: Sequence[Dataset]) -> str:
    """Return the combined content hash of the datasets, in the order given [hex]."""
    digest = hashlib.sha256()
    for ds in datasets:
        digest.update(ds.content_hash().encode())
    return digest.hexdigest()


def save(dt: xr.DataTree, path: Path | str) -> Path:
    """Write a result atomically: NetCDF (h5netcdf), or Zarr when ``path`` ends in .zarr.

    The result is written to a temporary file beside ``path`` and renamed, so an
    interrupted run never leaves a half-written result.

    Parameters
    ----------
    dt : xarray.DataTree
        Result of :func:`bayes_rheo.inference.fit.fit`.
    path : path
        Target.

    Returns
    -------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".zarr":
        tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
        try:
            shutil.rmtree(tmp)
            dt.to_zarr(tmp, consolidated=False)
            if path.exists():
                shutil.rmtree(path)
            _chmod_tree(tmp)
            os.replace(tmp, path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path
    with atomic_path(path, suffix=".nc") as tmp:
        dt.to_netcdf(tmp, engine="h5netcdf")
    return path


def load(path: Path | str, check: bool = True) -> xr.DataTree:
    """Read a result written by :func:`save`.

    Parameters
    ----------
    path : path
        NetCDF file or Zarr store.
    check : bool
        Validate the attrs (:class:`ResultAttrs`): a file that is not a result of
        ``bayes-rheo fit`` raises :class:`ResultError` naming its bad fields. A result
        written by another version loads, and says so in a warning.

    Returns
    -------
    xarray.DataTree
    """
    path = Path(path)
    if not path.exists():
        raise ResultError(f"{path}: no such result file")
    if path.suffix == ".zarr":
        dt = xr.open_datatree(path, engine="zarr", consolidated=False).load()
    else:
        try:
            with xr.open_datatree(path, engine="h5netcdf") as opened:
                dt = opened.load()
        except OSError as exc:
            raise ResultError(f"{path}: not a bayes_rheo result (NetCDF): {exc}") from None
    if check:
        attrs = check_identity(dt, str(path))
        from bayes_rheo._version import __version__

        if attrs.bayes_rheo_version != __version__:
            warnings.warn(
                f"{path}: written by bayes_rheo {attrs.bayes_rheo_version}, this is {__version__}",
                stacklevel=2,
            )
    return dt


def check_identity(dt: xr.DataTree, source: str = "result") -> ResultAttrs:
    """Check a result's attrs, its ``result_id`` and that its stored data are the data fitted.

    Raises :class:`ResultError` naming what disagrees: the attrs' schema, a
    ``result_id`` that is not the id of the stored spec, data hash and version, or stored
    datasets whose bytes do not hash to ``data_hash``.
    """
    attrs = result_attrs(dt, source)
    try:
        expected = attrs.result_id
    except SpecError as exc:
        raise ResultError(f"{source}: model_spec: {exc}") from None
    stored = dt.attrs.get("result_id")
    if stored is not None and stored != expected:
        raise ResultError(
            f"{source}: result_id: {stored} is not the id of the stored spec, data hash and "
            f"version ({expected}); the attrs were changed after the fit, or it was written "
            "by a bayes_rheo that identified results otherwise"
        )
    stored_data = stored_files(dt)
    if stored_data:
        found = hashlib.sha256()
        for files in stored_data.values():
            encoded = {name: text.encode("utf-8") for name, text in files.items()}
            found.update(files_hash(encoded).encode())
        if found.hexdigest() != attrs.data_hash:
            raise ResultError(
                f"{source}: datasets: the stored datasets' files do not hash to data_hash "
                f"({attrs.data_hash[:12]}...): they are not the data that were fitted"
            )
    return attrs


@dataclass(frozen=True, eq=False)
class StoredResult:
    """A result and what every reader of it needs, each worked out once.

    Attributes
    ----------
    tree : xarray.DataTree
        The result as written by ``bayes-rheo fit`` (posterior, log-likelihood, ...).
    source : str
        Where it came from, for messages (a file name).
    """

    tree: xr.DataTree
    source: str = "result"

    @classmethod
    def of(cls, result: StoredResult | xr.DataTree) -> StoredResult:
        """Return ``result`` itself, or a :class:`StoredResult` holding a DataTree."""
        return result if isinstance(result, StoredResult) else cls(result)

    @cached_property
    def attrs(self) -> ResultAttrs:
        """The validated attrs."""
        return result_attrs(self.tree, self.source)

    @cached_property
    def spec(self) -> ModelSpec:
        """The model spec the result was fitted with."""
        if "model_spec" not in self.tree.attrs:
            raise SpecError(
                f"{self.source}: no model_spec attribute (not a result of a bayes_rheo fit)"
            )
        return _spec_of(self.tree.attrs["model_spec"], self.source)

    @cached_property
    def datasets(self) -> list[Dataset]:
        """The fitted datasets, validated from the bytes the result stores."""
        return stored_datasets(self.tree, self.source)

    @cached_property
    def metas(self) -> dict[str, dict]:
        """Each stored dataset's parsed ``meta.toml``, by dataset name."""
        return stored_metas(self.tree)

    @cached_property
    def particles(self) -> dict[str, ParticleInfo]:
        """Material and shape composition of every particle type, by particle name."""
        return {
            meta["particle"]: ParticleInfo(meta["material"], dict(meta["shape"]))
            for meta in self.metas.values()
        }


@dataclass(frozen=True)
class ParticleInfo:
    """Material and shape composition (number fractions) of a particle type."""

    material: str
    shape: dict[str, float]


def load_result(path: Path | str, check: bool = True) -> StoredResult:
    """Read a result written by :func:`save` as a :class:`StoredResult` (see :func:`load`)."""
    return StoredResult(load(path, check=check), str(path))


def load_rivals(paths, result: StoredResult) -> dict[str, xr.DataTree]:
    """Read fits of other specs to the same data as ``result``, by model name (for LOO).

    A name the result or an earlier path already has is followed by the path.
    """
    taken = {result.tree.attrs.get("model_name")}
    others = {}
    for path in map(Path, paths):
        other = load(path)
        key = other.attrs.get("model_name", path.stem)
        if key in others or key in taken:
            key = f"{key} ({path})"
        others[key] = other
    return others


def sampling_time(dt: xr.DataTree) -> float:
    """Return the sampling time [s] the sampler recorded (no compilation), else wall time."""
    attrs = dt["posterior"].attrs
    for key in ("sampling_time", "sampling_time_s"):
        if key in attrs:
            return float(np.asarray(attrs[key]))
    return float(dt.attrs.get("wall_time_s", float("nan")))


def _chmod_tree(folder: Path) -> None:
    """Give a Zarr store made in a mkdtemp folder (0700) the user's normal permissions."""
    os.chmod(folder, file_mode() | 0o111)
    for root, dirs, files in os.walk(folder):
        for name in dirs:
            os.chmod(Path(root) / name, file_mode() | 0o111)
        for name in files:
            os.chmod(Path(root) / name, file_mode())
