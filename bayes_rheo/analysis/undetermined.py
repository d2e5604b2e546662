"""What data would decide a parameter the fit leaves undetermined, said in words.

For b this depends on the flows: how wide the layer past yield is (Eq. 9's stress
against each draw's mu_s) and whether any inner wall flows at its local fluidity.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from bayes_rheo.io.results import stored_metas


def yielded_width(dt: xr.DataTree) -> dict[str, float]:
    """Posterior median width of the layer where mu > mu_s, in grains, per dataset.

    From the stress profile of Eq. 9 with each draw's S0, tau0, r0, P and its particle
    type's mu_s; empty when the result does not carry them.
    """
    post = dt["posterior"]
    if not all(v in post.data_vars for v in ("S0", "tau0", "r0", "P", "mu_s")):
        return {}
    from bayes_rheo.forward.physics import shear_stress

    out = {}
    for meta in stored_metas(dt).values():
        name, cell, d = meta["dataset"], meta["cell"], meta["d"]
        if name not in post["S0"].coords["dataset"]:
            continue
        r = np.linspace(cell["R_i"], cell["R_o"], 400)[:, None]

        def draws(var, **where):
            return np.ravel(post[var].sel(**where).values)[None, :]

        tau = shear_stress(
            r,
            R_i=cell["R_i"],
            S0=draws("S0", dataset=name),
            tau0=draws("tau0", dataset=name),
            r0=draws("r0", dataset=name),
        )
        yielded = tau / draws("P", dataset=name) > draws("mu_s", particle=meta["particle"])
        width = yielded.mean(axis=0) * (cell["R_o"] - cell["R_i"]) / d
        out[name] = float(np.median(width))
    return out


def what_would_settle(name: str, dt: xr.DataTree | None) -> str:
    """In words, what data would decide an undetermined parameter.

    Only b's answer reads the fit ``dt`` (how wide its layers past yield are).
    """
    if name == "b":
        widths = {} if dt is None else yielded_width(dt)
        post = None if dt is None else dt["posterior"]
        local = post is not None and post.sizes.get("local_wall", 0) > 0
        if widths and max(widths.values()) < 3.0 and not local:
            return (
                "the flows are creeping: mu > mu_s over at most "
                f"{max(widths.values()):.1f} grains at the inner wall in any dataset "
                "(posterior median), and no inner wall flows at its local fluidity (each is "
                "held below it, a fluidity of its own that b does not enter); b needs runs "
                "whose wall yields and flows, sheared fast enough (or stress controlled) "
                "that the wall's inertial number reaches ~0.01, or mu > mu_s over several "
                "grains"
            )
        return (
            "b is set by the flowing layer (mu > mu_s); more datasets per type with a "
            "wider flowing layer, or v(r) measured more precisely there, would decide it"
        )
    if name == "nu":
        return (
            "nu sets how fast the cooperative length grows toward yield; v(r) over a wider "
            "range of |mu - mu_s| (runs at several wall stress ratios, or v tracked further "
            "into the creeping zone) would decide it"
        )
    if name == "A":
        return (
            "A sets the decay length of v(r) into the creeping zone; v(r) tracked over "
            "more decades of that decay, or more datasets per type at other pressures, "
            "would decide it"
        )
    return (
        "mu_s is set by where the flow turns from flowing to creeping; datasets per type "
        "at other wall stress ratios, or a more precise slow-run mu_s, would decide it"
    )
