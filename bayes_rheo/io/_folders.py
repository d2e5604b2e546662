"""Finding dataset folders: which paths hold a dataset, and folders of datasets expanded.

A path names a dataset folder, or one of its two files, or a folder of dataset folders
(such as ``data/``); :func:`_read` reads one of a dataset's files, reporting why not.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from bayes_rheo.io._problems import META, PROFILES, _Report

PathLike = str | os.PathLike[str]


def _read(file: Path, report: _Report) -> bytes | None:
    if not file.is_file():
        report("file", f"missing; every dataset folder needs {META} and {PROFILES}")
        return None
    try:
        return file.read_bytes()
    except OSError as error:
        report("file", f"cannot be read: {error.strerror}")
        return None


def _is_dataset_folder(folder: Path) -> bool:
    return (folder / META).is_file() or (folder / PROFILES).is_file()


def _dataset_subfolders(folder: Path) -> list[Path]:
    subfolders = (p for p in folder.iterdir() if p.is_dir() and _is_dataset_folder(p))
    return sorted(subfolders, key=lambda p: p.name)


def _as_folder(path: PathLike) -> Path:
    """Return the dataset folder of ``path``, which may also name one of its two files."""
    path = Path(path)
    if path.name in (META, PROFILES) and path.is_file():
        return path.parent
    return path


def _expand(paths: PathLike | Iterable[PathLike]) -> list[Path]:
    """List the dataset folders named by ``paths``, expanding folders of datasets."""
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    folders: dict[Path, Path] = {}  # resolved -> as given; the first occurrence wins
    for path in map(_as_folder, paths):
        subfolders = (
            [] if _is_dataset_folder(path) or not path.is_dir() else _dataset_subfolders(path)
        )
        for folder in subfolders or [path]:  # _inspect reports paths that are no dataset
            folders.setdefault(folder.resolve(), folder)
    return list(folders.values())
