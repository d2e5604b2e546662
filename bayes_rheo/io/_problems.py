"""Problems found in a dataset's files: the two files' names, and a collector of problems.

:class:`Problem` is one problem, at a file and a place in it; :class:`_Report` collects
one file's problems as its checks find them (:mod:`bayes_rheo.io._meta_check`,
:mod:`bayes_rheo.io._profiles_check`). Both are shared by those checks and by
:mod:`bayes_rheo.io.datasets`, whose public API holds :class:`Problem`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

META = "meta.toml"
PROFILES = "profiles.csv"


@dataclass(frozen=True)
class Problem:
    """One problem found in a dataset file.

    Attributes
    ----------
    file : Path
        The file (or folder) the problem is in.
    location : str
        Where in the file: a key such as ``cell.R_o``, ``row 7, column v``, ``header``,
        ``line 3`` (TOML syntax), ``file`` or ``path``.
    message : str
        What is wrong and what was expected.
    """

    file: Path
    location: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.location}: {self.message}"


class _Report:
    """Collects the problems of one file."""

    def __init__(self, file: Path):
        self.file = file
        self.problems: list[Problem] = []

    def __call__(self, location: str, message: str) -> None:
        self.problems.append(Problem(self.file, location, message))
