"""Dataset format: loading and validating ``data/<dataset>/`` folders.

A dataset is a folder named after the dataset, holding two files (SI units throughout).

``meta.toml``
    Top-level keys ``dataset``, ``particle`` (datasets with the same particle share
    ``mu_s``, ``A`` and ``b``), ``material``, ``d`` [m] and ``rho`` [kg/m^3], then the
    tables ``[shape]`` (number fractions by shape name, summing to 1), ``[cell]``
    (``R_i``, ``R_o`` [m], ``wall_speed`` [m/s]), ``[stress]`` (``P``, ``P_se`` and the
    optional pairs ``tau_i``, ``tau_i_se`` and ``tau_o``, ``tau_o_se`` [Pa]), the optional
    ``[slow_run]`` (``mu_s``, ``mu_s_se``) and the optional ``[provenance]`` (``synthetic``,
    ``note`` and, for synthetic data only, the free-form ``[provenance.truth]``), and the
    optional ``[tracking]`` that ``bayes-rheo profiles`` writes (``floor`` [m/s], the
    smallest speed the particle tracking resolves, which centres the likelihood's
    tracking floor; ``positional_noise`` [m], ``frame_rate``, ``frames``,
    ``block_frames``, ``ring_width`` [m], ``ring_start`` [m] (the first ring's inner
    edge), ``linked``, ``source``).
    Unknown keys are errors everywhere except inside ``[provenance.truth]``.
``profiles.csv``
    One row per ring, sorted by strictly increasing ``r``. Columns ``r`` [m], ``v`` [m/s]
    and ``v_se`` [m/s] are required; ``phi``, ``dv`` [m/s], ``tau`` [Pa] and ``P`` [Pa]
    are optional, each together with its ``*_se`` column. In optional columns a value
    and its standard error may be left empty together ("not measured at this ring").

Every problem in both files is collected before anything is raised, and each names the
file, the key or CSV row (numbered as in the file: the header is row 1) and what was
expected. :func:`validate` returns the problems; :func:`load_dataset` and
:func:`load_datasets` raise them all at once as a :class:`DatasetError`.

This module holds :class:`Dataset` and the public readers and writer; the checks are
private modules: :mod:`~bayes_rheo.io._meta_schema` (the pydantic schema of meta.toml),
:mod:`~bayes_rheo.io._meta_check` (meta.toml parsed, validated and its errors worded as
problems), :mod:`~bayes_rheo.io._profiles_check` (profiles.csv),
:mod:`~bayes_rheo.io._folders` (which paths are dataset folders) and
:mod:`~bayes_rheo.io._problems` (the file names and :class:`Problem`).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bayes_rheo.errors import InputError
from bayes_rheo.io._atomic import atomic_path, file_mode
from bayes_rheo.io._folders import (
    PathLike,
    _as_folder,
    _dataset_subfolders,
    _expand,
    _is_dataset_folder,
    _read,
)
from bayes_rheo.io._meta_check import _check_document, _check_meta
from bayes_rheo.io._meta_schema import MAX_RADIUS, SHAPE_SUM_TOLERANCE
from bayes_rheo.io._problems import META, PROFILES, Problem, _Report
from bayes_rheo.io._profiles_check import _check_profiles
from bayes_rheo.io.toml_text import to_toml

__all__ = [
    "FLOAT_FORMAT",
    "MAX_RADIUS",
    "META",
    "PROFILES",
    "SHAPE_SUM_TOLERANCE",
    "Dataset",
    "DatasetError",
    "PathLike",
    "Problem",
    "check_meta_document",
    "data_error",
    "dataset_files",
    "dataset_from_files",
    "files_hash",
    "load_dataset",
    "load_datasets",
    "validate",
    "write_dataset",
]

#: How profiles.csv writes its numbers (seven significant digits).
FLOAT_FORMAT = "%.6e"


# --------------------------------------------------------------------------- problems


class DatasetError(InputError, ValueError):
    """A dataset failed validation; ``str()`` lists every problem, one per line.

    Parameters
    ----------
    problems : iterable of Problem
        All problems found.

    Attributes
    ----------
    problems : list of Problem
        All problems found.
    """

    def __init__(self, problems: Iterable[Problem]):
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


def data_error(file: Path, location: str, message: str) -> DatasetError:
    """Return a :class:`DatasetError` with one problem."""
    return DatasetError([Problem(Path(file), location, message)])


# --------------------------------------------------------------------------- dataset


@dataclass(frozen=True, eq=False, kw_only=True)
class Dataset:
    """One validated dataset, as loaded by :func:`load_dataset`.

    Datasets compare by identity; use :meth:`content_hash` to compare contents.

    Attributes
    ----------
    name : str
        Dataset name, ``dataset`` in meta.toml (equal to the folder name).
    particle : str
        Particle type; datasets with the same particle share ``mu_s``, ``A`` and ``b``.
    material : str
        Grain material.
    d : float
        Mean grain diameter [m].
    rho : float
        Grain density [kg/m^3].
    shape : dict of str to float
        Number fraction of each grain shape [-]; the fractions sum to 1.
    R_i, R_o : float
        Inner and outer radius of the annular cell [m].
    wall_speed : float
        Speed of the driven inner wall, set by the motor [m/s].
    P, P_se : float
        Confining pressure and its standard error [Pa].
    tau_i, tau_i_se : float or None
        Inner-wall shear stress (from the torque) and its standard error [Pa].
    tau_o, tau_o_se : float or None
        Outer-wall shear stress (from the leaf springs) and its standard error [Pa].
    slow_mu_s, slow_mu_s_se : float or None
        Static friction coefficient ``tau_i / P`` from a very slow run, and its
        standard error [-].
    synthetic : bool
        Whether the data were generated by the simulator.
    note : str
        Free-text provenance note.
    truth : dict
        Generating values of a synthetic dataset (free-form; empty otherwise).
    tracking_floor : float or None
        The smallest speed the particle tracking resolves [m/s] (``[tracking] floor``,
        written by ``bayes-rheo profiles``); the likelihood's tracking floor is centred
        on it, or on the smallest ``v_se`` where it is not given.
    path : Path
        The dataset folder.
    profiles : pandas.DataFrame
        One row per ring in file order (strictly increasing ``r``), float columns as in
        profiles.csv; NaN marks a quantity not measured at that ring.
    files : dict of str to bytes
        The bytes of ``meta.toml`` and ``profiles.csv`` as read and validated: what a
        result stores of the data it was fitted to, and what :meth:`content_hash` is of.
    """

    name: str
    particle: str
    material: str
    d: float
    rho: float
    shape: dict[str, float]
    R_i: float
    R_o: float
    wall_speed: float
    P: float
    P_se: float
    tau_i: float | None
    tau_i_se: float | None
    tau_o: float | None
    tau_o_se: float | None
    slow_mu_s: float | None
    slow_mu_s_se: float | None
    synthetic: bool
    note: str
    truth: dict[str, Any]
    tracking_floor: float | None
    path: Path
    profiles: pd.DataFrame = field(repr=False)
    files: dict[str, bytes] = field(repr=False)

    @property
    def r(self) -> np.ndarray:
        """Ring radii [m]."""
        return self.profiles["r"].to_numpy(dtype=float)

    @property
    def v(self) -> np.ndarray:
        """Azimuthal speed at each ring [m/s]."""
        return self.profiles["v"].to_numpy(dtype=float)

    @property
    def v_se(self) -> np.ndarray:
        """Standard error of the speed at each ring [m/s]."""
        return self.profiles["v_se"].to_numpy(dtype=float)

    def has(self, column: str) -> bool:
        """Whether a profile column is present with at least one finite value.

        Parameters
        ----------
        column : str
            Column name, e.g. ``"phi"``.

        Returns
        -------
        bool
            True if ``column`` is in profiles.csv and measured at one ring or more.
        """
        if column not in self.profiles.columns:
            return False
        return bool(np.isfinite(self.profiles[column].to_numpy(dtype=float)).any())

    def content_hash(self) -> str:
        """SHA-256 of the raw bytes of meta.toml and profiles.csv, as loaded.

        The hash covers the file names, lengths and bytes only (not the folder path or
        modification times), so it is the same on every machine.

        Returns
        -------
        str
            Hexadecimal digest; empty for a dataset that holds no files (a resample).
        """
        return files_hash(self.files) if self.files else ""


def files_hash(files: Mapping[str, bytes]) -> str:
    """SHA-256 of a dataset's two files: each file's name, length and bytes, in order.

    The hash of :meth:`Dataset.content_hash`, and of a result's stored copy of the files.
    """
    digest = hashlib.sha256()
    for name in (META, PROFILES):
        data = files[name]
        digest.update(f"{name}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


# --------------------------------------------------------------------------- reading


def _inspect(folder: Path) -> tuple[Dataset | None, list[Problem]]:
    """Check one dataset folder; return the dataset (None on problems) and the problems."""
    if not folder.is_dir():
        what = "not a folder" if folder.exists() else "no such folder"
        return None, [Problem(folder, "path", f"{what}; expected a dataset folder")]
    if not _is_dataset_folder(folder):
        message = f"not a dataset folder: no {META} or {PROFILES}"
        if _dataset_subfolders(folder):
            message += " (it holds dataset folders: use load_datasets to load them all)"
        else:
            message += " here or in its subfolders"
        return None, [Problem(folder, "path", message)]

    meta_report, profiles_report = _Report(folder / META), _Report(folder / PROFILES)
    files = {META: _read(folder / META, meta_report)}
    files[PROFILES] = _read(folder / PROFILES, profiles_report)
    return _parse(folder, files, meta_report, profiles_report)


def _parse(
    folder: Path, files: dict[str, bytes | None], meta_report: _Report, profiles_report: _Report
) -> tuple[Dataset | None, list[Problem]]:
    """Check the two files' bytes; return the dataset (None on problems) and the problems.

    Where a file could not be read (None), the other is still checked and its problems
    returned.
    """
    meta_bytes, profiles_bytes = files[META], files[PROFILES]
    values = _check_meta(meta_bytes, folder, meta_report) if meta_bytes is not None else {}
    radii = values.get("cell.R_i"), values.get("cell.R_o")
    cell = radii if None not in radii else None
    profiles = None
    if profiles_bytes is not None:
        profiles = _check_profiles(profiles_bytes, cell, profiles_report)
    problems = meta_report.problems + profiles_report.problems
    if problems or meta_bytes is None or profiles_bytes is None or profiles is None:
        return None, problems
    dataset = Dataset(
        name=values["dataset"],
        particle=values["particle"],
        material=values["material"],
        d=values["d"],
        rho=values["rho"],
        shape=values["shape"],
        R_i=values["cell.R_i"],
        R_o=values["cell.R_o"],
        wall_speed=values["cell.wall_speed"],
        P=values["stress.P"],
        P_se=values["stress.P_se"],
        tau_i=values.get("stress.tau_i"),
        tau_i_se=values.get("stress.tau_i_se"),
        tau_o=values.get("stress.tau_o"),
        tau_o_se=values.get("stress.tau_o_se"),
        slow_mu_s=values.get("slow_run.mu_s"),
        slow_mu_s_se=values.get("slow_run.mu_s_se"),
        synthetic=values.get("provenance.synthetic", False),
        note=values.get("provenance.note", ""),
        truth=values.get("provenance.truth", {}),
        tracking_floor=values.get("tracking.floor"),
        path=folder,
        profiles=profiles,
        files={META: meta_bytes, PROFILES: profiles_bytes},
    )
    return dataset, []


def dataset_from_files(folder: PathLike, files: dict[str, bytes]) -> Dataset:
    """Validate a dataset given its two files' bytes (as a result stores them).

    Parameters
    ----------
    folder : path-like
        The folder the files are named by in messages (its name must be the dataset's).
    files : dict
        ``{"meta.toml": bytes, "profiles.csv": bytes}``.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        Listing every problem, as :func:`load_dataset` does.
    """
    folder = Path(folder)
    missing = [name for name in (META, PROFILES) if name not in files]
    if missing:
        raise data_error(folder, "file", f"{', '.join(missing)} missing")
    dataset, problems = _parse(
        folder, dict(files), _Report(folder / META), _Report(folder / PROFILES)
    )
    if problems:
        raise DatasetError(problems)
    assert dataset is not None
    return dataset


def _inspect_all(paths: PathLike | Iterable[PathLike]) -> tuple[list[Dataset], list[Problem]]:
    problems: list[Problem] = []
    datasets: list[Dataset] = []
    by_name: dict[str, Path] = {}
    for folder in _expand(paths):
        dataset, found = _inspect(folder)
        problems.extend(found)
        if dataset is None:
            continue
        if dataset.name in by_name:
            problems.append(
                Problem(
                    folder / META,
                    "dataset",
                    f"dataset name {dataset.name!r} is also used by {by_name[dataset.name]}; "
                    "expected unique names",
                )
            )
        by_name[dataset.name] = folder
        datasets.append(dataset)
    return datasets, problems


# --------------------------------------------------------------------------- public API


def load_dataset(path: PathLike) -> Dataset:
    """Load and validate one dataset folder.

    Parameters
    ----------
    path : str or path-like
        The dataset folder (or its meta.toml or profiles.csv).

    Returns
    -------
    Dataset
        The validated dataset.

    Raises
    ------
    DatasetError
        Listing every problem found in meta.toml and profiles.csv.
    """
    dataset, problems = _inspect(_as_folder(path))
    if problems:
        raise DatasetError(problems)
    assert dataset is not None
    return dataset


def load_datasets(paths: PathLike | Iterable[PathLike]) -> list[Dataset]:
    """Load and validate several datasets.

    Parameters
    ----------
    paths : path-like or iterable of path-like
        Dataset folders, or folders of dataset folders (such as ``data/``), which expand
        to their subfolders holding a meta.toml or profiles.csv, sorted by name.

    Returns
    -------
    list of Dataset
        The datasets in the order given (expanded folders sorted by name).

    Raises
    ------
    DatasetError
        Listing every problem in every dataset, including duplicate dataset names.
    """
    datasets, problems = _inspect_all(paths)
    if problems:
        raise DatasetError(problems)
    return datasets


def validate(paths: PathLike | Iterable[PathLike]) -> list[Problem]:
    """Check datasets without loading them for use; the files are only read.

    Parameters
    ----------
    paths : path-like or iterable of path-like
        As for :func:`load_datasets`.

    Returns
    -------
    list of Problem
        Every problem found, empty if all datasets are valid.
    """
    return _inspect_all(paths)[1]


def check_meta_document(document: dict[str, Any], file: Path) -> tuple[dict[str, Any], list]:
    """Check a parsed meta.toml document that lives in another file (a tracks cell file).

    The checks of ``meta.toml`` but the dataset-name-equals-folder rule, with every
    problem naming ``file``. Returns the valid values by dotted key and the problems.
    """
    # the folder check does not apply: the dataset folder is written from the name
    return _check_document(document, Path(file), None)


# --------------------------------------------------------------------------- writing


def dataset_files(meta: dict[str, Any], profiles: pd.DataFrame) -> dict[str, bytes]:
    """Return the two files of a dataset as the format writes them (not yet checked).

    Parameters
    ----------
    meta : dict
        The ``meta.toml`` document (nested tables as dicts).
    profiles : pandas.DataFrame
        One row per ring, the columns of ``profiles.csv``.

    Returns
    -------
    dict
        ``{"meta.toml": bytes, "profiles.csv": bytes}``; numbers in profiles.csv as
        :data:`FLOAT_FORMAT`.
    """
    table = profiles.to_csv(index=False, float_format=FLOAT_FORMAT, lineterminator="\n")
    return {META: to_toml(meta).encode("utf-8"), PROFILES: table.encode("utf-8")}


def write_dataset(
    folder: PathLike, meta: dict[str, Any], profiles: pd.DataFrame, *, replace: bool = True
) -> Dataset:
    """Check a dataset and write its folder; return it as loaded.

    The files are validated before anything is written (:func:`dataset_from_files`: a
    :class:`DatasetError` names every problem, and nothing reaches disk), then each is
    written beside its target and renamed over it, so a reader never sees a
    half-written file; a new folder appears with both files at once.

    Parameters
    ----------
    folder : path-like
        The dataset folder, named after the dataset (created if missing).
    meta, profiles
        As for :func:`dataset_files`.
    replace : bool
        Whether an existing folder's files may be replaced; if not, an existing folder
        is an error.

    Returns
    -------
    Dataset
    """
    folder = Path(folder)
    files = dataset_files(meta, profiles)
    dataset = dataset_from_files(folder, files)
    if folder.exists() and not replace:
        raise data_error(
            folder, "path", "already exists; expected a new folder (nothing is overwritten)"
        )
    if folder.exists():
        for name, data in files.items():
            with atomic_path(folder / name) as tmp:
                tmp.write_bytes(data)
        return dataset
    # a new folder appears whole: built beside its place under a temporary name
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        os.chmod(tmp, file_mode() | 0o111)
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dataset
