"""Shape versus material: which of mu_s, A, b each sets, and how sure we are.

Everything is computed from posterior draws of a hierarchical fit (``bayes-rheo fit``
with a spec whose hierarchy has shape and material effects) and, for the model
comparison, from fits of the other structures to the same data.

Decision rule: a region of practical equivalence (ROPE), as in Kruschke's HDI+ROPE
rule, applied per parameter theta and per kind of effect. The contrasts of a kind are
the pairs of particle types that differ only in shape (same material) or only in
material (same shape composition); each is ``d = log theta_1 - log theta_2`` and the
ROPE is ``|d| <= log(1 + ROPE)`` (10%). For each kind:

- **present**: some contrast lies outside the ROPE with posterior probability
  >= ``DECISIVE`` (0.95): ``p_present = max_k P(|d_k| > log 1.1)``;
- **absent**: all of its contrasts lie inside the ROPE together with posterior
  probability >= ``DECISIVE``: ``p_absent = P(|d_k| <= log 1.1 for every k)``;
- **undetermined**: neither; the data do not decide.

The verdict per parameter names what is established: ``"shape+material"``,
``"shape"`` or ``"material"`` for the kinds present; ``"neither"`` only when every kind
with a contrast in the data is shown absent; ``"undetermined"`` when no kind is present
and at least one is not shown absent (a weakly identified parameter, whose contrasts
are wide, lands here, never in ``"neither"``). The report says in words what data
would settle an undetermined parameter.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from bayes_rheo.analysis.summary import HDI_PROB
from bayes_rheo.forward.params import FIXED_EXPONENT
from bayes_rheo.io.results import ParticleInfo, StoredResult
from bayes_rheo.io.spec import PARAMETERS

#: Relative difference below which two particle types count as practically equal.
ROPE = 0.10
#: Posterior probability of a difference beyond the ROPE that counts as an effect.
DECISIVE = 0.95
#: The verdict of a fit that has not converged (``compare`` without ``--force``).
WITHHELD = "withheld"
RULE = (
    f"per kind of effect: present if some contrast differs by more than {ROPE:.0%} with "
    f"P >= {DECISIVE}; absent if every contrast lies within {ROPE:.0%} with P >= "
    f"{DECISIVE}; otherwise undetermined"
)


def particle_info(dt: xr.DataTree | StoredResult) -> dict[str, ParticleInfo]:
    """Material and shape composition of every particle type in a result."""
    return StoredResult.of(dt).particles


def contrast_pairs(info: dict[str, ParticleInfo]) -> list[dict]:
    """Pairs of particle types that differ in shape only or in material only.

    Shape contrasts: within each material, every pure-shape type against the material's
    circles (or its first pure shape). Material contrasts: every type against the
    composition-matched mixture of the reference material (the one with most types),
    when that material has the needed pure shapes.
    """
    pairs = []
    by_material: dict[str, dict[str, str]] = {}
    for p, pi in info.items():
        if len(pi.shape) == 1:
            by_material.setdefault(pi.material, {})[next(iter(pi.shape))] = p
    for material, pure in sorted(by_material.items()):
        base = "circle" if "circle" in pure else sorted(pure)[0]
        for shape, p in sorted(pure.items()):
            if shape != base:
                pairs.append(
                    {
                        "name": f"{shape} - {base} ({material})",
                        "kind": "shape",
                        "a": {p: 1.0},
                        "b": {pure[base]: 1.0},
                    }
                )
    if not by_material:
        return pairs
    counts = {m: sum(pi.material == m for pi in info.values()) for m in by_material}
    ref = max(sorted(counts), key=counts.get)
    ref_pure = by_material[ref]
    for p, pi in sorted(info.items()):
        if pi.material == ref or not all(s in ref_pure for s in pi.shape):
            continue
        mix = {ref_pure[s]: w for s, w in pi.shape.items()}
        label = " + ".join(f"{w:g} {ref_pure[s]}" for s, w in pi.shape.items())
        pairs.append(
            {"name": f"{p} - {ref} ({label})", "kind": "material", "a": {p: 1.0}, "b": mix}
        )
    return pairs


def _log_combo(post, name, weights: dict[str, float]) -> xr.DataArray:
    return sum(w * np.log(post[name].sel(particle=p)) for p, w in weights.items())


def hdi(x, prob: float = HDI_PROB) -> tuple[float, float]:
    """Highest-density interval of draws of any shape (ArviZ's, on the flattened draws)."""
    import arviz as az

    lo, hi = az.hdi(np.ravel(x), prob=prob)
    return float(lo), float(hi)


def _contrast_draws(dt: xr.DataTree) -> list[tuple[dict, str, np.ndarray]]:
    """(pair, parameter, draws of d = log theta_a - log theta_b) for every contrast."""
    post = dt["posterior"]
    out = []
    for pair in contrast_pairs(particle_info(dt)):
        for name in PARAMETERS:
            if name in post.data_vars:
                diff = _log_combo(post, name, pair["a"]) - _log_combo(post, name, pair["b"])
                out.append((pair, name, np.ravel(diff.values)))
    return out


def contrasts(dt: xr.DataTree) -> list[dict]:
    """Posterior of every contrast for mu_s, A, b (ratio theta_a / theta_b)."""
    rows = []
    rope = np.log1p(ROPE)
    for pair, name, diff in _contrast_draws(dt):
        lo, hi = hdi(np.exp(diff))
        rows.append(
            {
                "parameter": name,
                "contrast": pair["name"],
                "kind": pair["kind"],
                "ratio_mean": float(np.mean(np.exp(diff))),
                "ratio_hdi_low": lo,
                "ratio_hdi_high": hi,
                "p_beyond_rope": float(np.mean(np.abs(diff) > rope)),
                "p_inside_rope": float(np.mean(np.abs(diff) <= rope)),
            }
        )
    return rows


def group_scales(dt: xr.DataTree) -> list[dict]:
    """Posterior of sigma_shape and sigma_material per parameter, and P(shape > material)."""
    post = dt["posterior"]
    rows = []
    for name in PARAMETERS:
        row = {"parameter": name}
        draws = {}
        for group in ("shape", "material"):
            var = f"sigma_{group}_{name}"
            if var in post.data_vars:
                x = post[var].values
                draws[group] = x
                lo, hi = hdi(x)
                row[f"sigma_{group}"] = {"mean": float(x.mean()), "hdi_low": lo, "hdi_high": hi}
        if len(draws) == 2:
            row["p_shape_gt_material"] = float(np.mean(draws["shape"] > draws["material"]))
        if len(row) > 1:
            rows.append(row)
    return rows


def effect_state(p_present: float, p_absent: float) -> str:
    """``"present"``, ``"absent"`` or ``"undetermined"`` by the ROPE rule."""
    if p_present >= DECISIVE:
        return "present"
    if p_absent >= DECISIVE:
        return "absent"
    return "undetermined"


def verdict(dt: xr.DataTree) -> dict[str, dict]:
    """Apply the rule: per parameter, each kind's state, its probabilities, and the word.

    Returns
    -------
    dict
        ``{param: {"verdict": word, "effects": {kind: {"state", "p_present",
        "p_absent", "contrasts"}}}}``; a kind with no contrast in the data is left out
        of ``effects``.
    """
    rope = np.log1p(ROPE)
    by_param: dict[str, dict[str, list[np.ndarray]]] = {}
    for pair, name, diff in _contrast_draws(dt):
        by_param.setdefault(name, {}).setdefault(pair["kind"], []).append(diff)
    out = {}
    for name in PARAMETERS:
        if name not in by_param:
            continue
        effects = {}
        for kind, diffs in by_param[name].items():
            d = np.abs(np.stack(diffs))  # (contrast, draw)
            p_present = float(np.max(np.mean(d > rope, axis=1)))
            p_absent = float(np.mean(np.all(d <= rope, axis=0)))
            effects[kind] = {
                "state": effect_state(p_present, p_absent),
                "p_present": p_present,
                "p_absent": p_absent,
                "contrasts": len(diffs),
            }
        present = [
            k for k in ("shape", "material") if effects.get(k, {}).get("state") == "present"
        ]
        if present:
            word = "+".join(present)
        elif all(e["state"] == "absent" for e in effects.values()):
            word = "neither"
        else:
            word = "undetermined"
        out[name] = {"verdict": word, "effects": effects}
    return out


def exponent_verdict(dt: xr.DataTree) -> dict | None:
    """Judge the free exponent against Eq. 7's 1/2 by the ROPE rule; None if nu is not free.

    Per particle type, ``d = log(nu / (1/2))``: **present** (nu departs from 1/2) when
    ``P(|d| > log 1.1) >= DECISIVE``, **absent** (1/2 holds to within 10%) when ``P(|d|
    <= log 1.1) >= DECISIVE``, else **undetermined**. The word over all types:
    ``"present"`` if any type's departure is, ``"absent"`` if every type's 1/2 holds,
    else ``"undetermined"``; the population value (the hierarchy's intercept) gets its
    own state.

    Returns
    -------
    dict or None
        ``{"verdict", "rule", "particles": {type: {"state", "p_present", "p_absent",
        "mean", "hdi_low", "hdi_high"}}, "population": {...} or None}``.
    """
    post = dt["posterior"]
    if "nu" not in post.data_vars:
        return None
    rope = np.log1p(ROPE)

    def judged(x) -> dict:
        x = np.ravel(x)
        d = np.abs(np.log(x / FIXED_EXPONENT))
        p_present, p_absent = float(np.mean(d > rope)), float(np.mean(d <= rope))
        lo, hi = hdi(x)
        return {
            "state": effect_state(p_present, p_absent),
            "p_present": p_present,
            "p_absent": p_absent,
            "mean": float(x.mean()),
            "hdi_low": lo,
            "hdi_high": hi,
        }

    particles = {
        str(p): judged(post["nu"].sel(particle=p).values)
        for p in post["nu"].coords["particle"].values
    }
    states = [row["state"] for row in particles.values()]
    if "present" in states:
        word = "present"
    elif all(state == "absent" for state in states):
        word = "absent"
    else:
        word = "undetermined"
    population = judged(post["nu_population"].values) if "nu_population" in post else None
    return {
        "verdict": word,
        "rule": (
            f"nu against 1/2: present if it departs from 1/2 by more than {ROPE:.0%} with P >= "
            f"{DECISIVE}; absent if it lies within {ROPE:.0%} of 1/2 with P >= {DECISIVE}; "
            "otherwise undetermined"
        ),
        "particles": particles,
        "population": population,
    }
