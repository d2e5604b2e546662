"""The cell's centre: fitted from the tracks or checked against them; positions about it.

Grains in a Couette cell move on circles: the centre is the point about which every
track keeps its radius (:func:`fit_centre`). A given centre is refused where the tracks
circle about another one (:func:`_check_centre`), and positions outside the annulus
about it name the scale or the centre that put them there (:func:`_outside_message`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from bayes_rheo.tracks.cell import Cell, TracksError

#: Positions outside the annulus beyond this fraction mean a wrong centre or scale.
OUTSIDE_MAX = 0.01
#: A given centre this many grain diameters from the tracks' own is named wrong.
CENTRE_TOLERANCE_D = 0.1
#: The given centre is checked on the tracks of this many grains, at most this many
#: of their detections.
CENTRE_CHECK_GRAINS = 500
CENTRE_CHECK_POSITIONS = 50_000
#: Misfit increase (in units of the noise variance; chi-square, 2 dof) the tracks
#: must show at the given centre before it is refused.
CENTRE_CHI2 = 50.0


def fit_centre(df: pd.DataFrame, start: tuple[float, float] | None = None) -> tuple[float, float]:
    """Find the point about which every track keeps its radius (least squares, x, y units).

    Uses the tracks with at least 10 detections; starts from the circle through all
    positions (an algebraic fit), which is the centre when the field sees whole rings
    and close to it for an arc.
    """
    from scipy.optimize import least_squares

    residuals, x, y, _ = _radius_residuals(df)
    if start is None:
        # Kasa fit: x^2 + y^2 = 2 a x + 2 b y + c
        M = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
        a, b, _ = np.linalg.lstsq(M, x**2 + y**2, rcond=None)[0]
        start = (a, b)
    sol = least_squares(residuals, np.asarray(start, float), x_scale="jac")
    return float(sol.x[0]), float(sol.x[1])


def _radius_residuals(df: pd.DataFrame):
    """Each track's radii about a centre ``c`` less their mean: ``residuals(c)``.

    Uses the tracks with at least 10 detections (at least 3 of them); also returns their
    positions x, y and how many tracks they are.
    """
    counts = df["particle"].map(df["particle"].value_counts())
    use = df[counts >= 10]
    if use["particle"].nunique() < 3:
        raise TracksError(
            "tracks: centre = 'fit' needs at least 3 grains tracked over 10 frames or more"
        )
    x, y = use["x"].to_numpy(float), use["y"].to_numpy(float)
    codes, _ = pd.factorize(use["particle"])
    n = np.bincount(codes)

    def residuals(c):
        r = np.hypot(x - c[0], y - c[1])
        mean = np.bincount(codes, r) / n
        return r - mean[codes]

    return residuals, x, y, n.size


def _polar_positions(df: pd.DataFrame, cell: Cell, messages: list[str]):
    """Positions about the cell's centre in metres, those outside the annulus dropped.

    Returns the table ``particle, frame, r, theta`` sorted by particle and frame, and
    the centre (in the tracks' units).
    """
    tr, metres = cell.tracks, cell.metres_per_unit
    if tr.centre == "fit":
        centre = fit_centre(df)
        messages.append(f"centre fitted from the tracks: ({centre[0]:.6g}, {centre[1]:.6g})")
    else:
        centre = (float(tr.centre[0]), float(tr.centre[1]))
    if tr.field is None:
        # without a field of view the camera must see the whole annulus, centre included
        xs, ys = df["x"].to_numpy(float), df["y"].to_numpy(float)
        if not (xs.min() < centre[0] < xs.max() and ys.min() < centre[1] < ys.max()):
            raise TracksError(
                f"{cell.path}: tracks.centre: ({centre[0]:.6g}, {centre[1]:.6g}) lies "
                f"outside the positions (x {xs.min():.6g} to {xs.max():.6g}, y "
                f"{ys.min():.6g} to {ys.max():.6g}); expected the centre in the tracks' "
                "units, or tracks.field set when the camera sees only part of the cell"
            )
    X = (df["x"].to_numpy(float) - centre[0]) * metres
    Y = (df["y"].to_numpy(float) - centre[1]) * metres
    r = np.hypot(X, Y)
    outside = (r < cell.R_i) | (r > cell.R_o)
    if outside.mean() > OUTSIDE_MAX:
        raise TracksError(_outside_message(cell, r, outside, centre))
    if tr.centre != "fit":
        _check_centre(df, centre, cell)
    if outside.any():
        messages.append(
            f"dropped {int(outside.sum())} of {len(r)} positions outside the annulus "
            f"(R_i to R_o about the centre; {outside.mean():.2%})"
        )
    keep = ~outside
    d = pd.DataFrame(
        {
            "particle": df["particle"].to_numpy()[keep],
            "frame": df["frame"].to_numpy()[keep],
            "r": r[keep],
            "theta": np.arctan2(Y, X)[keep],
        }
    ).sort_values(["particle", "frame"], kind="stable")
    return d, centre


def _check_centre(df: pd.DataFrame, centre, cell: Cell) -> None:
    """Raise if the tracks circle about a point other than the given centre.

    A centre off by ``e`` moves every grain's radius by up to ``e`` over its orbit,
    smearing the rings (and emptying arcs of those near a wall): beyond
    ``CENTRE_TOLERANCE_D`` grain diameters the given centre is refused, with the one
    the tracks of ``CENTRE_CHECK_GRAINS`` grains that travel a grain diameter or more
    circle about (grains at rest say nothing and leave the given centre standing).
    """
    # only tracks that travel a grain diameter or more say where they circle
    g = df.groupby("particle")
    span = np.hypot(g["x"].max() - g["x"].min(), g["y"].max() - g["y"].min())
    moving = span.index[span.to_numpy() * cell.metres_per_unit >= cell.d]
    if moving.size < 10:
        return
    ids = np.sort(moving.to_numpy())[:CENTRE_CHECK_GRAINS]
    part = df[df["particle"].isin(ids)]
    # every k-th detection of those tracks: a circle needs far fewer than a record has
    step = max(1, len(part) // CENTRE_CHECK_POSITIONS)
    part = part.iloc[::step]
    try:
        fitted = fit_centre(part, start=centre)
    except TracksError:
        return
    off = math.hypot(fitted[0] - centre[0], fitted[1] - centre[1])
    # the tracks must decide: the given centre's misfit beyond the fitted one's by far
    # more than the positional noise explains (grains at rest fit any centre)
    residuals, x, _, tracks = _radius_residuals(part)
    rss_fit = float(np.sum(residuals(fitted) ** 2))
    rss_given = float(np.sum(residuals(centre) ** 2))
    dof = x.size - tracks - 2
    decided = (rss_given - rss_fit) > CENTRE_CHI2 * rss_fit / max(dof, 1)
    if decided and off * cell.metres_per_unit > CENTRE_TOLERANCE_D * cell.d:
        raise TracksError(
            f"{cell.path}: tracks.centre: the tracks circle about ({fitted[0]:.6g}, "
            f"{fitted[1]:.6g}), {off:.3g} units ({off * cell.metres_per_unit / cell.d:.2g} "
            f"grain diameters) from the given ({centre[0]:.6g}, {centre[1]:.6g}), which "
            "would smear every ring by as much; expected the centre of the cell in the "
            'tracks\' units, or centre = "fit"'
        )


def _outside_message(cell: Cell, r: np.ndarray, outside: np.ndarray, centre) -> str:
    """Say why grains lie outside the annulus: the scale, if rescaling puts them inside.

    A pixel size off by a factor (or pixels read as metres, ``pixel_size = "m"``) moves
    every radius by that factor about the centre: if one factor puts all but
    ``OUTSIDE_MAX`` of the positions between the walls, the scale is named and the
    pixel size that would do given; otherwise the centre is.
    """
    tr = cell.tracks
    where = (
        f"{int(outside.sum())} of {len(r)} positions ({outside.mean():.0%}) lie outside "
        f"the annulus R_i = {cell.R_i:g} m to R_o = {cell.R_o:g} m about the centre "
        f"({centre[0]:.6g}, {centre[1]:.6g}); radii span {r.min():.3g} to {r.max():.3g} m"
    )
    lo, hi = np.quantile(r, [OUTSIDE_MAX / 2, 1 - OUTSIDE_MAX / 2])
    if hi > 0 and lo > 0 and hi / lo <= cell.R_o / cell.R_i:
        # the factors that put the spread inside [R_i, R_o]
        k_lo, k_hi = cell.R_i / lo, cell.R_o / hi
        if not (k_lo <= 1.25 and k_hi >= 0.8):
            m = cell.metres_per_unit
            fits = f"{m * k_lo:.3g} to {m * k_hi:.3g} m per pixel"
            return (
                f"{cell.path}: tracks.pixel_size: {where}. Scaled by {k_lo:.3g} to "
                f"{k_hi:.3g} they would all lie between the walls: "
                + (
                    f'are the positions in pixels? pixel_size is "m"; {fits} would fit'
                    if tr.pixel_size == "m"
                    else f"is pixel_size ({tr.pixel_size} m per unit) off? {fits} would fit"
                )
            )
    return (
        f"{cell.path}: tracks.centre: {where}: expected the centre and pixel_size "
        f"({tr.pixel_size}) to put every grain between the walls"
    )
