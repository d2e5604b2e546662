"""Result files: write atomically, read back, and the facts every reader needs.

A result is the xarray DataTree :func:`bayes_rheo.inference.fit.fit` returns; this
module reads and writes it without importing the sampler.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import xarray as xr

from bayes_rheo.errors import ResultError
from bayes_rheo.io._atomic import atomic_path, file_mode
from bayes_rheo.io.datasets import Dataset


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


def load(path: Path | str) -> xr.DataTree:
    """Read a result written by :func:`save`.

    Parameters
    ----------
    path : path
        NetCDF file or Zarr store.

    Returns
    -------
    xarray.DataTree
    """
    path = Path(path)
    if not path.exists():
        raise ResultError(f"{path}: no such result file")
    if path.suffix == ".zarr":
        return xr.open_datatree(path, engine="zarr", consolidated=False).load()
    try:
        with xr.open_datatree(path, engine="h5netcdf") as dt:
            return dt.load()
    except OSError as exc:
        raise ResultError(f"{path}: not a bayes_rheo result (NetCDF): {exc}") from None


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
