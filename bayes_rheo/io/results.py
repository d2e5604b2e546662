"""Result files: write atomically, read back, and the facts every reader needs.

A result is the xarray DataTree :func:`bayes_rheo.inference.fit.fit` returns; this
module reads and writes it without importing the sampler. Its attrs follow one schema
(:class:`ResultAttrs`): the package version, the model spec (JSON), the content hash
of the data, the seed and the wall time. The data themselves are its ``datasets``
group (each dataset's ``meta.toml`` and ``profiles.csv`` as text, so a result file is
self-contained). Readers get
the stored datasets back through :func:`stored_metas` and :func:`stored_datasets`, and
ask whether a file is a fit of given data with a given spec through :func:`is_fit_of`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import tomllib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import xarray as xr
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from bayes_rheo.errors import ResultError
from bayes_rheo.io._atomic import atomic_path, file_mode
from bayes_rheo.io.datasets import Dataset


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
        """Identity of what was fitted: the spec, the data and the package version."""
        digest = hashlib.sha256()
        for part in (self.model_spec, self.data_hash, self.bayes_rheo_version):
            digest.update(part.encode())
        return digest.hexdigest()[:16]


def result_attrs(dt: xr.DataTree, source: str = "result") -> ResultAttrs:
    """Validate a result's attrs; a :class:`ResultError` names every bad field."""
    try:
        return ResultAttrs.model_validate(dict(dt.attrs))
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or 'attrs'}: {e['msg']}" for e in exc.errors()
        )
        raise ResultError(f"{source}: not a result of bayes-rheo fit ({problems})") from None


#: The files of a dataset a result stores, and their variables in its ``datasets`` group.
STORED_FILES = {"meta.toml": "meta_toml", "profiles.csv": "profiles_csv"}


def datasets_group(datasets: Sequence[Dataset]) -> xr.Dataset:
    """Return the ``datasets`` group of a result: each dataset's files as text, on ``dataset``.

    The data a result was fitted to travel with it, so that every reader (summary,
    compare, plots) works from the file alone; :func:`stored_datasets` gives them back.
    """
    variables = {
        var: ("dataset", np.array([(ds.path / file).read_text() for ds in datasets], object))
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


def stored_datasets(dt: xr.DataTree, folder: Path | str) -> list[Dataset]:
    """Write the datasets stored in a result into ``folder`` and load them (validated)."""
    from bayes_rheo.io.datasets import load_datasets

    folder = Path(folder)
    paths = []
    for name, files in stored_files(dt).items():
        target = folder / name
        target.mkdir(parents=True, exist_ok=True)
        for file, text in files.items():
            (target / file).write_text(text)
        paths.append(target)
    return load_datasets(paths)


def is_fit_of(dt: xr.DataTree, datasets: Sequence[Dataset], spec) -> bool:
    """Whether ``dt`` is a fit of exactly these data with exactly this spec."""
    return (
        dt.attrs.get("data_hash") == data_hash(datasets)
        and dt.attrs.get("model_spec") == spec.model_dump_json()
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
        attrs = result_attrs(dt, str(path))
        from bayes_rheo import __version__

        if attrs.bayes_rheo_version != __version__:
            import warnings

            warnings.warn(
                f"{path}: written by bayes_rheo {attrs.bayes_rheo_version}, this is {__version__}",
                stacklevel=2,
            )
    return dt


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
