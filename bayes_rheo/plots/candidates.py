"""The design figure: what each candidate run would tell about a parameter.

Named for the runs it draws, so that ``bayes_rheo.plots.design`` is the figure function.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from bayes_rheo.plots._common import _plain_log_axis


def design(rows: list[dict], target: str = "b"):
    """Predicted posterior sd of log ``target`` against wall speed, one line per pressure.

    ``rows`` from :func:`bayes_rheo.analysis.design.design`; candidates of one particle
    type and cell make a line per pressure (others are points); today's sd is the dashed
    line, and a filled marker says the wall yields at its local fluidity in most draws.
    """
    fig, ax = plt.subplots(figsize=(5.2, 3.6), constrained_layout=True)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r[f"sd_predicted_{target}"] is not None:
            groups.setdefault((r["particle"], r["cell"], r["P"]), []).append(r)
    colours = plt.cm.viridis(np.linspace(0.1, 0.85, max(len(groups), 1)))
    for (particle, cell, P), colour in zip(sorted(groups), colours, strict=True):
        g = sorted(groups[(particle, cell, P)], key=lambda r: r["wall_speed_over_d"])
        x = [r["wall_speed_over_d"] for r in g]
        y = [r[f"sd_predicted_{target}"] for r in g]
        style = "-" if len(g) > 1 else ""
        ax.plot(x, y, style, color=colour, label=f"{particle}, {P / 1000:g} kPa")
        for xi, yi, r in zip(x, y, g, strict=True):
            filled = (r["local_fraction"] or 0) > 0.5
            ax.plot(xi, yi, "o", color=colour, mfc=colour if filled else "white", ms=4)
    for k, x in enumerate(sorted({r["cell_wall_speed_over_d"] for r in rows})):
        label = "the fitted runs' speed" if k == 0 else None
        ax.axvline(x, color="0.6", ls=":", lw=1, label=label)
    now = sorted({round(r[f"sd_now_{target}"], 6) for r in rows})
    for k, sd in enumerate(now):
        ax.axhline(sd, color="0.4", ls="--", lw=1, label="today's sd" if k == 0 else None)
    ax.set_xscale("log")
    _plain_log_axis(ax.xaxis)
    ax.set_xlabel("inner-wall speed U / d [1/s]")
    ax.set_ylabel(f"predicted posterior sd of log {target}")
    ax.set_ylim(bottom=0)
    ax.set_title(f"which run next: the information about {target}", fontsize=10)
    ax.legend(fontsize=7, frameon=False)
    return fig
