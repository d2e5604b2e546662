"""Positions per frame: read and check the table of detections, link them into tracks.

The table is trackpy's: ``frame, x, y`` and optionally ``particle``, as CSV or Parquet.
Without ``particle`` the positions are linked by ``trackpy.link`` (:func:`link`).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_rheo.tracks.cell import Cell, TracksError

REQUIRED = ("frame", "x", "y")


def load_tracks(path: Path | str) -> pd.DataFrame:
    """Read a positions table (CSV, or Parquet for ``.parquet`` / ``.pq``) and check it.

    Raises
    ------
    TracksError
        Naming the file and the column or row: a missing column, NaN or non-numeric
        values, non-integer frames, frames out of order, a grain seen twice in a frame.
    """
    path = Path(path)
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        else:
            df = pd.read_csv(path)
    except FileNotFoundError:
        raise TracksError(f"{path}: no such file") from None
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise TracksError(f"{path}: cannot read as a table of positions: {exc}") from None
    return check_tracks(df, str(path))


def check_tracks(df: pd.DataFrame, source: str = "tracks") -> pd.DataFrame:
    """Check a positions DataFrame; return ``frame, x, y[, particle]`` as numbers.

    Rows are numbered as in a CSV file (the header is row 1).
    """
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise TracksError(
            f"{source}: header: missing column(s) {', '.join(missing)}; expected frame, x, "
            "y and optionally particle (trackpy's columns), found "
            + ", ".join(map(str, df.columns))
        )
    columns = [*REQUIRED, *(["particle"] if "particle" in df.columns else [])]
    out = pd.DataFrame(index=df.index)
    problems = []
    for c in columns:
        values = pd.to_numeric(df[c], errors="coerce")
        bad = np.flatnonzero(values.isna().to_numpy())
        if bad.size:
            rows = ", ".join(str(i + 2) for i in bad[:5]) + (" ..." if bad.size > 5 else "")
            problems.append(
                f"{source}: column {c}: {bad.size} empty, NaN or non-numeric value(s), "
                f"row(s) {rows}; expected a number in every row"
            )
        out[c] = values
    if problems:
        raise TracksError("\n".join(problems))
    for c in ("frame", "particle"):
        if c in out and not np.all(out[c] == np.round(out[c])):
            i = int(np.flatnonzero(out[c] != np.round(out[c]))[0])
            raise TracksError(
                f"{source}: row {i + 2}, column {c}: {out[c].iloc[i]!r} is not a whole "
                "number; expected integer frame numbers and particle ids"
            )
    frame = out["frame"].to_numpy()
    back = np.flatnonzero(np.diff(frame) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise TracksError(
            f"{source}: row {i + 2}, column frame: frame {int(frame[i])} after frame "
            f"{int(frame[i - 1])}: frames out of order; expected rows sorted by frame "
            "(as trackpy writes them)"
        )
    out["frame"] = out["frame"].astype(np.int64)
    if "particle" in out:
        out["particle"] = out["particle"].astype(np.int64)
        dup = out.duplicated(["frame", "particle"]).to_numpy()
        if dup.any():
            i = int(np.flatnonzero(dup)[0])
            raise TracksError(
                f"{source}: row {i + 2}: particle {out['particle'].iloc[i]} appears twice "
                f"in frame {out['frame'].iloc[i]}; expected one position per grain and frame"
            )
    if len(out) == 0:
        raise TracksError(f"{source}: no rows; expected positions per frame")
    return out.reset_index(drop=True)


def link(df: pd.DataFrame, cell: Cell) -> pd.DataFrame:
    """Link positions without identities into tracks with ``trackpy.link``.

    The search radius is ``search_range`` grain diameters; the inner wall's
    displacement per frame must stay inside it, or the links would be guesses.
    """
    import trackpy

    per_frame = cell.wall_speed / cell.tracks.frame_rate
    radius = cell.tracks.search_range * cell.d
    if per_frame > radius:
        raise TracksError(
            f"{cell.path}: tracks.frame_rate: the inner wall moves {per_frame / cell.d:.2g} "
            f"grain diameters per frame, more than the linking radius search_range = "
            f"{cell.tracks.search_range:g} d: the grains cannot be linked reliably; expected "
            "tracks with a particle column, or a frame rate giving under "
            f"{cell.tracks.search_range:g} d per frame"
        )
    trackpy.quiet()
    with warnings.catch_warnings():
        # trackpy 0.7 calls pandas APIs that pandas 3 deprecates; nothing for a user to do
        warnings.filterwarnings("ignore", module=r"trackpy(\.|$)")
        linked = trackpy.link(
            df[["frame", "x", "y"]].copy(),
            search_range=radius / cell.metres_per_unit,
            memory=cell.tracks.memory,
        )
    return linked.sort_values(["frame", "particle"]).reset_index(drop=True)
