"""Synthetic datasets from the cooperative model (or a rival), in the bundled format.

The flows are rate controlled, as in the experiment: the motor sets the wall speed, and
the shear-stress level ``S0`` is found by root finding so that the first ring of grains
moves at ``slip * wall_speed``. Measurement noise follows what a camera and the stress
sensors give: multiplicative noise on the time-averaged speed plus a tracking floor
(speeds far below it come out as noise of the floor's size), noise on phi(r), on the
velocity fluctuation, on the wall stresses and P, and photoelastic tau(r), P(r) profiles
for photoelastic particles. Every generating value is written to ``[provenance.truth]``.

A particle type with ``rheology = "gradient"`` flows by the gradient model instead
(:mod:`bayes_rheo.forward.gradient`; its ``A`` is that model's ``sqrt(nu)``), with the
same walls: the wall fluidity ``g_w`` sets the wall's inertial number
``I_w = mu_w g_w T``; with ``rheology = "local"`` by the local law (Eq. 5: ``A`` and the
walls unused, no flow below yield). The data of a rival rheology, for model recovery.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy.optimize import brentq

from bayes_rheo.errors import OptionError
from bayes_rheo.forward import gradient
from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.params import FlowParams
from bayes_rheo.io import datasets
from bayes_rheo.io.resources import shipped

DEFAULT_SPEC = shipped("data") / "simulation.toml"

#: The simulator solves on a grid four times finer than the inference default, so the
#: synthetic data do not share the likelihood's discretisation error.
SIMULATION_CELLS_PER_GRAIN = 64


@dataclass(frozen=True)
class SimulatedDataset:
    """A simulated dataset before it is written.

    Attributes
    ----------
    meta : dict
        Content of ``meta.toml``.
    profiles : pandas.DataFrame
        Content of ``profiles.csv``.
    truth : dict
        Generating values (also inside ``meta``).
    """

    meta: dict
    profiles: pd.DataFrame
    truth: dict

    def write(self, folder: Path | str) -> None:
        """Check and write ``meta.toml`` and ``profiles.csv`` into ``folder``, atomically.

        The checks and the atomic write are :func:`bayes_rheo.io.datasets.write_dataset`'s
        (``folder`` is created if missing).
        """
        datasets.write_dataset(Path(folder), self.meta, self.profiles)


def _gradient_flow(S0: float, params: dict) -> gradient.GradientSolution:
    """Solve the gradient model's flow at ``S0``, its walls at ``I_w = mu_w g_w T``."""
    P, R_i, R_o = params["P"], params["R_i"], params["R_o"]
    T = ph.microscopic_time(params["d"], params["rho"], P)
    stress = dict(R_i=R_i, S0=S0, tau0=params["tau0"], r0=params["r0"])
    walls = {
        f"I_{side}": float(ph.shear_stress(r, **stress) / P * params[f"g_{side}"] * T)
        for side, r in (("i", R_i), ("o", R_o))
    }
    keep = ("grid", "R_i", "R_o", "d", "rho", "P", "tau0", "r0", "mu_s", "A", "b")
    return gradient.solve_gradient_flow(S0=S0, **{k: params[k] for k in keep}, **walls)


def _speed_at(r, S0: float, params: dict, rheology: str) -> np.ndarray:
    """Return the speed at ``r`` [m/s] of the flow at ``S0`` under ``rheology``."""
    return _solve(S0, params, rheology).speed_at(r)


def _solve(S0: float, params: dict, rheology: str):
    """Solve the flow at ``S0`` under ``rheology`` (``speed_at`` and the fields)."""
    if rheology == "gradient":
        return _gradient_flow(S0, params)
    return ph.solve_flow(S0=S0, rheology=rheology, **params)


def rate_controlled_S0(target_v, r_first, params, *, lo=0.5, hi=3.0, rheology="cooperative"):
    """Find ``S0`` [Pa] such that the speed at ``r_first`` is ``target_v`` [m/s].

    Parameters
    ----------
    target_v : float
        Imposed speed of the first ring [m/s].
    r_first : float
        Radius of the first ring [m].
    params : dict
        Every argument of :func:`bayes_rheo.forward.physics.speed_profile` except ``S0``.
    lo, hi : float
        Search bracket for ``S0 / (mu_s P)``.
    rheology : {"cooperative", "gradient", "local"}
        The flow's rheology.

    Returns
    -------
    float
        S0 [Pa].
    """
    scale = params["mu_s"] * params["P"]

    def misfit(x):
        v = _speed_at(np.array([r_first]), x * scale, params, rheology)[0]
        return np.log(max(v, 1e-300)) - np.log(target_v)

    if misfit(lo) > 0 or misfit(hi) < 0:
        raise OptionError(
            f"no S0 in [{lo}, {hi}] mu_s P gives v = {target_v:g} m/s at r = {r_first:g} m "
            "(the simulation spec's wall_speed and slip ask for a flow the rheology cannot make)"
        )
    return brentq(misfit, lo, hi, xtol=1e-12) * scale


def simulate_dataset(name, dataset_spec, particle, cell, common, rng) -> SimulatedDataset:
    """Simulate one dataset.

    Parameters
    ----------
    name : str
        Dataset name.
    dataset_spec : dict
        The ``[[dataset]]`` entry (P, P_se, particle, optional photoelastic; optional
        ``wall_speed`` [m/s] in place of the cell's, and ``wall_ratio`` for a
        stress-controlled run, with ``wall_local_fraction`` in (0, 1]: the inner
        wall's fluidity over its local one, 1 unless given (a wall that yields; below
        1 a transitional wall, past yield and sheared less than its stress asks)).
    particle : dict
        The particle type's entry (material, shape, d, rho, mu_s, A, b, phi_i, phi_rcp;
        optional ``nu``, the cooperative length's exponent, 1/2 unless given; optional
        ``rheology``, ``"cooperative"`` unless ``"gradient"`` or ``"local"``).
    cell : dict
        ``R_i``, ``R_o`` [m], ``wall_speed`` [m/s].
    common : dict
        Shared assumptions (see ``data/simulation.toml``).
    rng : numpy.random.Generator
        Random numbers.

    Returns
    -------
    SimulatedDataset
    """
    d, rho = particle["d"], particle["rho"]
    R_i, R_o = cell["R_i"], cell["R_o"]
    U = dataset_spec.get("wall_speed", cell["wall_speed"])  # a run may drive the wall faster
    P = dataset_spec["P"]
    r = np.arange(R_i + d / 4, R_o - d / 8, d / 2)  # rings of width d/2
    g_i = common["g_i_per_wall_rate"] * U / d
    grid = Grid.default(R_i, R_o, d, SIMULATION_CELLS_PER_GRAIN)
    params = dict(
        grid=grid,
        R_i=R_i,
        R_o=R_o,
        d=d,
        rho=rho,
        P=P,
        tau0=common["tau0_over_P"] * P,
        r0=common["r0_over_d"] * d,
        mu_s=particle["mu_s"],
        A=particle["A"],
        b=particle["b"],
        g_i=g_i,
        g_o=common["g_o_over_g_i"] * g_i,
    )
    rheology = particle.get("rheology") or "cooperative"
    if "nu" in particle and particle["nu"] is not None:  # xi = A d |mu - mu_s|^-nu
        if rheology != "cooperative":
            raise OptionError(f"dataset {name}: nu is the cooperative length's exponent; "
                              f"the {rheology} rheology has none")  # fmt: skip
        params["nu"] = float(particle["nu"])
    if "wall_ratio" in dataset_spec:
        # stress controlled: S0 = wall_ratio mu_s P, and the inner wall at a fraction of
        # its local fluidity g_loc(R_i): all of it for a wall that yields, as in a
        # flowing layer; a few percent for a transitional wall
        S0 = dataset_spec["wall_ratio"] * particle["mu_s"] * P
        mu_w = ph.shear_stress(R_i, R_i=R_i, S0=S0, tau0=params["tau0"], r0=params["r0"]) / P
        T = ph.microscopic_time(d, rho, P)
        fraction = dataset_spec.get("wall_local_fraction", 1.0)
        number = isinstance(fraction, int | float) and not isinstance(fraction, bool)
        if not (number and 0.0 < fraction <= 1.0):
            raise OptionError(
                f"dataset {name}: wall_local_fraction = {fraction!r}, expected a number in (0, 1]"
            )
        g_loc = ph.local_fluidity(mu_w, mu_s=particle["mu_s"], b=particle["b"], T=T)
        params["g_i"] = fraction * float(g_loc)
        params["g_o"] = common["g_o_over_g_i"] * params["g_i"]
    else:
        S0 = rate_controlled_S0(common["slip"] * U, r[0], params, rheology=rheology)
    sol = _solve(S0, params, rheology)
    # the random draws, in this order: kinematics, stresses, the slow run
    profiles = _kinematics(r, sol, params, particle, common, rng)
    stress, photo = _stresses(r, S0, params, dataset_spec, common, rng)
    profiles |= photo
    truth = (
        {k: float(v) for k, v in params.items() if k != "grid"}
        | {
            "S0": float(S0),
            "phi_i": particle["phi_i"],
            "phi0": common["phi0"],
            "phi_rcp": particle["phi_rcp"],
            "F_slope": common["F_slope"],
            "slip": common["slip"],
            "v_floor": common["v_floor"],
            "inner": "dirichlet",
            "outer": "dirichlet",
            "S0_paper_reference": dataset_spec["S0_paper"],
        }
        | ({"rheology": rheology} if rheology != "cooperative" else {})
    )
    meta = {
        "dataset": name,
        "particle": dataset_spec["particle"],
        "material": particle["material"],
        "d": d,
        "rho": rho,
        "shape": dict(particle["shape"]),
        "cell": {"R_i": R_i, "R_o": R_o, "wall_speed": U},
        "stress": stress,
        "slow_run": {
            "mu_s": particle["mu_s"] + particle["mu_s_se"] * rng.standard_normal(),
            "mu_s_se": particle["mu_s_se"],
        },
        "provenance": {
            "synthetic": True,
            "note": (
                "Synthetic: simulated by bayes_rheo from the cooperative model with the "
                "rheology of Fazelpour, Tang & Daniels Table 2; rate controlled (S0 solved "
                "so the first ring moves at slip * wall_speed); see data/README.md."
                if rheology == "cooperative"
                else "Synthetic: simulated by bayes_rheo from the gradient model (Bouzid et "
                "al. 2013, as transcribed; A = sqrt(nu)); not the paper's rheology."
                if rheology == "gradient"
                else "Synthetic: simulated by bayes_rheo from the local rheology (Eq. 5, no "
                "nonlocal term; A unused); not the paper's rheology."
            ),
            "truth": truth,
        },
    }
    return SimulatedDataset(meta, pd.DataFrame(profiles), truth)


def _kinematics(r, sol, params, particle, common, rng) -> dict:
    """Tracked speed, packing fraction and velocity fluctuations at the rings, with noise.

    Speed: multiplicative noise, then the tracking floor (the magnitude of a noisy
    mean). Fluctuations: ``dv = g d / F(phi)`` (Eq. 11) with the same floor.
    """
    d, floor, rel = params["d"], common["v_floor"], common["v_rel_se"]
    v = sol.speed_at(r)
    v_noisy = v * np.exp(rel * rng.standard_normal(r.size))
    v_obs = np.hypot(v_noisy, floor * rng.standard_normal(r.size))
    phi = ph.packing_fraction(
        r, R_i=params["R_i"], phi0=common["phi0"], r0=params["r0"], phi_i=particle["phi_i"]
    )
    phi_obs = phi + common["phi_se"] * rng.standard_normal(r.size)
    F = common["F_slope"] * (particle["phi_rcp"] - phi)
    dv = np.interp(r, sol.r, sol.g) * d / F
    dv_obs = np.hypot(dv * np.exp(common["dv_rel_se"] * rng.standard_normal(r.size)), floor)
    return {
        "r": r,
        "v": v_obs,
        "v_se": np.hypot(rel * v_obs, floor),
        "phi": phi_obs,
        "phi_se": np.full(r.size, common["phi_se"]),
        "dv": dv_obs,
        "dv_se": np.hypot(common["dv_rel_se"] * dv_obs, floor),
    }


def _stresses(r, S0, params, dataset_spec, common, rng) -> tuple[dict, dict]:
    """Draw the measured P, and the wall stresses or photoelastic tau(r), P(r) profiles.

    Returns the ``[stress]`` table of ``meta.toml`` and the profile columns to add.
    """
    R_i, R_o, P = params["R_i"], params["R_o"], params["P"]
    tau0, r0 = params["tau0"], params["r0"]
    stress = {"P": P + dataset_spec["P_se"] * rng.standard_normal(), "P_se": dataset_spec["P_se"]}
    if dataset_spec.get("photoelastic", False):
        margin = common["photo_margin_d"] * params["d"]
        inside = (r > R_i + margin) & (r < R_o - margin)
        tau = ph.shear_stress(r, R_i=R_i, S0=S0, tau0=tau0, r0=r0)
        rel_p = common["photo_rel_se"]
        tau_obs = tau * (1 + rel_p * rng.standard_normal(r.size))
        P_obs = P * (1 + rel_p * rng.standard_normal(r.size))
        nan = np.full(r.size, np.nan)
        return stress, {
            "tau": np.where(inside, tau_obs, nan),
            "tau_se": np.where(inside, rel_p * tau, nan),
            "P": np.where(inside, P_obs, nan),
            "P_se": np.where(inside, rel_p * P, nan),
        }
    tau_wall_o = float(ph.shear_stress(R_o, R_i=R_i, S0=S0, tau0=tau0, r0=r0))
    se_i = common["tau_i_rel_se"] * S0
    se_o = common["tau_o_rel_se"] * tau_wall_o
    stress |= {
        "tau_i": S0 + se_i * rng.standard_normal(),
        "tau_i_se": se_i,
        "tau_o": tau_wall_o + se_o * rng.standard_normal(),
        "tau_o_se": se_o,
    }
    return stress, {}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]


class _Cell(_Strict):
    R_i: Positive
    R_o: Positive
    wall_speed: Positive


class _Common(_Strict):
    slip: Positive
    g_i_per_wall_rate: Positive
    g_o_over_g_i: Positive
    tau0_over_P: NonNegative
    r0_over_d: Positive
    phi0: float
    F_slope: Positive
    v_rel_se: Positive
    v_floor: Positive
    phi_se: Positive
    dv_rel_se: Positive
    tau_i_rel_se: Positive
    tau_o_rel_se: Positive
    photo_rel_se: Positive
    photo_margin_d: NonNegative


class _Particle(_Strict):
    material: str = Field(min_length=1)
    shape: dict[str, Annotated[float, Field(gt=0, le=1)]] = Field(min_length=1)
    d: Positive
    rho: Positive
    mu_s: Positive
    mu_s_se: Positive
    A: Positive
    b: Positive
    nu: Positive | None = None
    rheology: Literal["cooperative", "gradient", "local"] = "cooperative"
    phi_i: Annotated[float, Field(gt=0, lt=1)]
    phi_rcp: Annotated[float, Field(gt=0, lt=1)]


class _Run(_Strict):
    name: str = Field(min_length=1)
    particle: str = Field(min_length=1)
    P: Positive
    P_se: Positive
    S0_paper: float
    wall_speed: Positive | None = None
    wall_ratio: Positive | None = None
    wall_local_fraction: Annotated[float, Field(gt=0, le=1)] | None = None
    photoelastic: bool = False


class _Scenario(_Strict):
    seed: int
    cell: _Cell
    common: _Common
    particle: dict[str, _Particle] = Field(min_length=1)
    dataset: list[_Run] = Field(min_length=1)


def _field(loc: tuple, data: dict) -> str:
    """Spell a pydantic location as the scenario file does: ``dataset glass-x: wall_ratio``."""
    if len(loc) >= 2 and loc[0] == "dataset" and isinstance(loc[1], int):
        runs = data.get("dataset") or []
        entry = runs[loc[1]] if loc[1] < len(runs) else {}
        name = entry.get("name") if isinstance(entry, dict) else None
        rest = ".".join(str(x) for x in loc[2:])
        return f"dataset {name or f'#{loc[1] + 1}'}: {rest or '(the entry)'}"
    if len(loc) >= 2 and loc[0] == "particle":
        return f"[particle.{loc[1]}] " + ".".join(str(x) for x in loc[2:])
    return ".".join(str(x) for x in loc) or "(top level)"


def check_scenario(data: dict) -> None:
    """Check a scenario's keys and values; raise :class:`OptionError` listing every problem.

    Each problem names the table or dataset, the key, what was expected and what was
    given. The dataset names must be unique and their particle types defined.
    """
    problems = []
    try:
        _Scenario.model_validate(data)
    except ValidationError as exc:
        for err in exc.errors():
            got = err.get("input")
            given = "" if err["type"] == "missing" else f", got {got!r}"
            problems.append(f"{_field(err['loc'], data)}: {err['msg'].lower()}{given}")
    runs = [e for e in data.get("dataset") or [] if isinstance(e, dict)]
    names = [e.get("name") for e in runs]
    for name in sorted({n for n in names if n is not None and names.count(n) > 1}):
        problems.append(f"dataset {name}: the name is used by {names.count(name)} datasets")
    types = data.get("particle") if isinstance(data.get("particle"), dict) else {}
    for e in runs:
        if isinstance(e.get("particle"), str) and e["particle"] not in types:
            problems.append(
                f"dataset {e.get('name')}: particle = {e['particle']!r} has no "
                f"[particle.{e['particle']}] table (defined: {', '.join(sorted(types)) or 'none'})"
            )
    if problems:
        raise OptionError("; ".join(problems))


def load_scenario(path: Path | str = DEFAULT_SPEC) -> dict:
    """Read and check a simulation scenario (TOML: the cell, the particle types and the runs).

    Parameters
    ----------
    path : path
        Spec file.

    Returns
    -------
    dict

    Raises
    ------
    OptionError
        Naming the file and every key that is missing, unknown or of the wrong kind
        (:func:`check_scenario`), or where the file is not TOML.
    """
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise OptionError(f"{path}: not a TOML file ({exc})") from None
    try:
        check_scenario(data)
    except OptionError as exc:
        raise OptionError(f"{path}: {exc}") from None
    return data


def simulate_all(spec: dict) -> dict[str, SimulatedDataset]:
    """Simulate every dataset of a spec, each with its own seeded stream.

    Parameters
    ----------
    spec : dict
        As read by :func:`load_scenario`.

    Returns
    -------
    dict
        Dataset name to :class:`SimulatedDataset`.
    """
    out = {}
    seeds = np.random.SeedSequence(spec["seed"]).spawn(len(spec["dataset"]))
    for entry, seed in zip(spec["dataset"], seeds, strict=True):
        particle = spec["particle"][entry["particle"]]
        rng = np.random.default_rng(seed)
        out[entry["name"]] = simulate_dataset(
            entry["name"], entry, particle, spec["cell"], spec["common"], rng
        )
    return out


def stale_datasets(sims: dict[str, SimulatedDataset], out: Path) -> list[Path]:
    """Return the files under ``out`` that differ from the simulated datasets ``sims``.

    Each dataset's files are compared as text with the files :meth:`SimulatedDataset.write`
    would write (a file missing counts as differing).
    """
    stale = []
    for name, sim in sims.items():
        for file, data in datasets.dataset_files(sim.meta, sim.profiles).items():
            path = Path(out) / name / file
            if not path.exists() or path.read_text() != data.decode("utf-8"):
                stale.append(path)
    return stale


def candidate_run(dt, candidate, *, draw: int, seed: int = 0, name: str | None = None):
    """Simulate a design candidate (:mod:`bayes_rheo.io.candidates`) from one posterior draw.

    The run :func:`bayes_rheo.analysis.design.design` predicts, made real: the type's
    (mu_s, A, b) and the reference cell's basal friction, packing layer and wall
    fluidities from draw ``draw`` (flat index over chains and draws), the operating
    point the design finds the cell reaches (:func:`bayes_rheo.problem.operating.operating_point`:
    of a rate-controlled run's operating points, the one continuous with the reference
    run), and the measurement noise of ``data/simulation.toml``. A latent wall is
    simulated rate controlled (its point is the only one near the reached stress on its
    branch); a wall at its local fluidity stress controlled at the reached stress with
    ``g_i = g_loc(R_i)`` (the same point, without a second root to land on).

    Returns
    -------
    SimulatedDataset
    """
    from bayes_rheo.io.results import StoredResult
    from bayes_rheo.problem import operating

    result = StoredResult.of(dt)
    spec = result.spec
    post = dt["posterior"]
    idx = np.array([draw])
    datasets = {ds.name: ds for ds in result.datasets}
    ds = datasets[operating.candidate_cell(candidate, datasets)]
    ref = operating.reference_cell(post, ds, idx)
    predicted = None
    if candidate.particle is None:  # a new shape x material: the hierarchy's prediction
        from bayes_rheo.analysis.new_types import predict_new_type

        predicted = predict_new_type(dt, candidate.shape, candidate.material)
    theta = operating.type_draws(post, candidate, idx, predicted)
    U = operating.wall_speed(candidate, ds)
    op = operating.operating_point(
        theta, ref, spec, candidate.P, U, wall_ratio=candidate.wall_ratio
    )
    if not op.solved[0]:
        raise ValueError(
            f"candidate {candidate.label!r}: no operating point at draw {draw} (the design "
            "found none for this draw either)"
        )
    flow = FlowParams(*op.params[0])
    common = dict(load_scenario()["common"])
    common |= {
        "slip": ref.slip,
        "g_i_per_wall_rate": flow.g_i * ds.d / U,
        "g_o_over_g_i": flow.g_o / flow.g_i,
        "tau0_over_P": flow.tau0 / flow.P,
        "r0_over_d": flow.r0 / ds.d,
    }
    phi = {k: float(ref.draws[k][0]) for k in ("phi_i", "phi0") if ref.draws[k] is not None}
    common["phi0"] = phi.get("phi0", common["phi0"])
    particle = {
        "material": candidate.material or ds.material,
        "shape": dict(candidate.shape or ds.shape),
        "d": ds.d,
        "rho": ds.rho,
        "mu_s": float(flow.mu_s),
        "mu_s_se": ds.slow_mu_s_se or 0.02,
        "A": float(flow.A),
        "b": float(flow.b),
        "phi_i": phi.get("phi_i", 0.77),
        "phi_rcp": float((ds.truth or {}).get("phi_rcp", 0.84)),
    }
    entry = {
        "particle": candidate.particle or f"{particle['material']}-{'+'.join(particle['shape'])}",
        "P": candidate.P,
        "P_se": ds.P_se / ds.P * candidate.P,
        "S0_paper": 0.0,
    }
    if op.local[0]:
        entry["wall_ratio"] = float(flow.S0 / (flow.mu_s * flow.P))
    cell = {"R_i": ds.R_i, "R_o": ds.R_o, "wall_speed": U}
    label = name or f"candidate-{ds.particle}-{candidate.P / 1000:g}kPa-{U / ds.d:g}dps"
    rng = np.random.default_rng(seed)
    return simulate_dataset(label, entry, particle, cell, common, rng)
