"""Uncertainty of a model-free analysis by parametric bootstrap of its dataset.

A dataset is redrawn from the standard errors of its measurements (:func:`resample`)
and the analysis applied to each redraw (:func:`bootstrap`); the spread of the results
is the analysis's standard error (the kinematic ``mu_s`` and ``A``, ``F(phi)``:
:mod:`.kinematics`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from bayes_rheo.io.datasets import Dataset


def resample(ds: Dataset, rng: np.random.Generator) -> Dataset:
    """Return a copy of ``ds`` with every measurement redrawn from its standard error.

    Speeds and fluctuations are redrawn log-normally (``v * exp(N(0, v_se / v))``),
    packing fractions, photoelastic profiles and wall stresses normally. The copy's
    ``content_hash()`` is empty: it is not the content of any file.
    """
    prof = ds.profiles.copy()
    n = len(prof)
    for column, log in (("v", True), ("dv", True), ("phi", False), ("tau", False), ("P", False)):
        if column not in prof.columns or f"{column}_se" not in prof.columns:
            continue
        x, se = prof[column].to_numpy(float), prof[f"{column}_se"].to_numpy(float)
        z = rng.standard_normal(n)
        prof[column] = x * np.exp(z * se / x) if log else x + z * se

    def draw(value, se):
        return None if value is None else float(value + se * rng.standard_normal())

    return dataclasses.replace(
        ds,
        files={},  # not the content of any file
        profiles=prof,
        P=draw(ds.P, ds.P_se),
        tau_i=draw(ds.tau_i, ds.tau_i_se),
        tau_o=draw(ds.tau_o, ds.tau_o_se),
    )


def bootstrap(ds: Dataset, analysis: Callable[[Dataset], object], n: int = 200, seed: int = 0):
    """Apply ``analysis`` to ``n`` parametric resamples of ``ds`` (:func:`resample`).

    Resamples where the analysis fails (a fit that does not converge on that draw)
    are skipped; the list returned may be shorter than ``n``.
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        try:
            out.append(analysis(resample(ds, rng)))
        except (ValueError, RuntimeError, np.linalg.LinAlgError):
            continue
    return out


__all__ = ["bootstrap", "resample"]
