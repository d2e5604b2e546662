"""The positional noise of the detections: given, or from radial displacements.

In the slowest ring, ``sigma^2 = (4 MSD_1 - MSD_2) / 6`` from the radial displacements
at lags 1 and 2 removes a steady motion (:func:`_positional_noise`); where the same
estimate from lags 2 and 4 disagrees, a rattle is mixed in and it is only an upper bound
(:class:`_Noise`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from bayes_rheo.tracks.cell import Cell


@dataclass(frozen=True)
class _Noise:
    """The positional noise [m], its variance's standard error, and whether it is a bound.

    ``bounds_only``: a rattle mixed into the estimate makes it an upper bound, safe to
    add (the floor), not to subtract (from the block variance, or from the speeds'
    variance for delta_v).
    """

    sigma: float
    sigma2_se: float
    bounds_only: bool


def _noise_estimate(d: pd.DataFrame, samples: pd.DataFrame, cell: Cell, messages) -> _Noise:
    """Return the positional noise: given, or from the slowest ring's radial displacements."""
    tr = cell.tracks
    # positional noise from the slowest ring's radial displacements at lags 1 and 2
    sigma, sigma2_se, steady = _positional_noise(d, samples)
    if tr.positional_noise is not None:
        messages.append(
            f"positional noise {tr.positional_noise:.3g} m as given (tracks.positional_noise); "
            f"the radial displacements would say {sigma:.3g} m"
        )
        sigma, sigma2_se = tr.positional_noise, 0.0
    bounds_only = tr.positional_noise is None and not steady
    if bounds_only:
        messages.append(
            f"positional noise {sigma:.3g} m is uncertain: the slowest ring's radial "
            "displacements at lags 1, 2 and 4 are not detection noise plus a steady motion "
            "(grains rattling at the frame scale look like noise); it is taken as an upper "
            "bound, so the floor and v_se may be large and delta_v is left out; give "
            "tracks.positional_noise if it is measured on grains at rest or a fixed marker"
        )
    return _Noise(sigma, sigma2_se, bounds_only)


def _positional_noise(d: pd.DataFrame, samples: pd.DataFrame) -> tuple[float, float, bool]:
    """Positional noise [m] from radial displacements at lags 1 and 2 in the slowest ring.

    Returns sigma, the standard error of sigma^2 and whether the displacements look like
    noise plus a steady motion. ``sigma^2 = (4 MSD_1 - MSD_2) / 6`` with each mean's
    error from its squares' spread, inflated by 1.5 for the overlap of successive
    displacements (two Gaussian displacements sharing one position correlate their
    squares by 1/4). The same estimate from lags 2 and 4 must agree within five
    standard errors and 30%; where it does not, the radial motion at the frame scale
    (a rattle) is mixed into the estimate.
    """
    p = d["particle"].to_numpy()
    f = d["frame"].to_numpy()
    rr = d["r"].to_numpy()
    lag = {}
    for k in (1, 2, 4):
        same = (p[k:] == p[:-k]) & (f[k:] - f[:-k] == k)
        j = np.flatnonzero(same)
        lag[k] = pd.DataFrame({"dr2": (rr[j + k] - rr[j]) ** 2, "r": rr[j]})
    speeds = samples.groupby("ring")["u"].mean().abs()
    counts = samples.groupby("ring").size()
    candidates = speeds[counts >= 200].sort_values()
    if candidates.empty:
        candidates = speeds.sort_values()
    width = samples.groupby("ring")["r"].agg(["min", "max"])

    def estimate(a, b):
        # sigma^2 from the mean squared displacements at lags k and 2k, and its se
        s2 = (4.0 * a.mean() - b.mean()) / 6.0
        se = math.sqrt(1.5 * (16 * a.var() / len(a) + b.var() / len(b))) / 6.0
        return s2, se

    for ring in candidates.index[:3]:
        lo, hi = width.loc[ring, "min"], width.loc[ring, "max"]
        m = {k: lag[k][(lag[k]["r"] >= lo) & (lag[k]["r"] <= hi)]["dr2"] for k in lag}
        if len(m[1]) > 50 and len(m[2]) > 50:
            s2, se = estimate(m[1], m[2])
            if s2 > 0:
                steady = True
                if len(m[4]) > 50:
                    s2_far, se_far = estimate(m[2], m[4])
                    gap = abs(s2_far - s2)
                    steady = gap <= max(5.0 * math.hypot(se, se_far), 0.3 * s2)
                return float(math.sqrt(s2)), float(se), steady
    m1 = lag[1]["dr2"]
    if not len(m1):
        return 0.0, 0.0, False
    return (
        float(math.sqrt(max(m1.mean(), 0.0) / 2.0)),
        float(math.sqrt(1.5 * m1.var() / len(m1)) / 2.0),
        False,
    )
