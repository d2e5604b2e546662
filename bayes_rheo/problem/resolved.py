"""The fit's problem: datasets and a spec, checked and resolved once (:func:`resolve`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import xarray as xr

from bayes_rheo.errors import OptionError
from bayes_rheo.forward import kernel
from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.params import FIXED_EXPONENT, FLOW_PARAMS, STRESS_PARAMS
from bayes_rheo.io.datasets import Dataset, DatasetError, Problem, data_error
from bayes_rheo.io.spec import ModelSpec
from bayes_rheo.problem.observation import (
    WallRegime,
    inner_wall_regimes,
    ring_mask,
    sampled_walls,
    unsampled_wall_fluidity,
    wall_law_enters,
    wall_modes,
)


@dataclass(frozen=True)
class GroupDesign:
    """Shapes and materials of the particle types.

    Attributes
    ----------
    shapes, materials : list of str
        Levels present in the data (sorted).
    weights : ndarray, shape (particle, shape)
        Shape composition by number of each particle type.
    material : ndarray of int, shape (particle,)
        Material index of each particle type.
    """

    shapes: list[str]
    materials: list[str]
    weights: np.ndarray
    material: np.ndarray

    @classmethod
    def of(cls, datasets: Sequence[Dataset], particles: list[str]) -> GroupDesign:
        """Return the design of ``particles`` (sorted names) from the datasets' grains."""
        first = {p: next(ds for ds in datasets if ds.particle == p) for p in particles}
        shapes = sorted({s for ds in first.values() for s in ds.shape})
        materials = sorted({ds.material for ds in first.values()})
        weights = np.array([[first[p].shape.get(s, 0.0) for s in shapes] for p in particles])
        material = np.array([materials.index(first[p].material) for p in particles])
        return cls(shapes, materials, weights, material)


@dataclass(frozen=True, eq=False)
class FitProblem:
    """A spec on a set of datasets, with everything the stages of a fit ask of the pair.

    Attributes
    ----------
    datasets : tuple of Dataset
        The data, in the model's order (the ``dataset`` dim).
    spec : ModelSpec
        The model spec.
    regimes : tuple of WallRegime
        Each dataset's inner wall regime
        (:func:`bayes_rheo.problem.observation.inner_wall_regimes`).
    local : ndarray of bool
        Datasets whose inner wall has a local regime, alone or weighed against the latent
        one (rheologies with a field equation only).
    either : ndarray of bool
        Those whose regime the fit weighs (a subset of ``local``).
    wall_law : bool
        Whether the ``local`` walls follow the wall law, each at a fraction f of its
        local fluidity (:func:`bayes_rheo.problem.observation.wall_law_enters`).
    particles : list of str
        Particle types, sorted (the ``particle`` dim).
    particle_index : ndarray of int
        Each dataset's particle type, as an index into ``particles``.
    design : GroupDesign
        Shapes and materials of the particle types.
    modes : tuple of str
        The forward model's inner and outer boundary modes.
    sampled_walls : tuple of str
        The wall fluidities that are model quantities.
    rings : tuple of ndarray
        Each dataset's ring radii inside the cell (the likelihood's rings).
    layout : ndarray, shape (dataset, 8)
        The kernel's layout row of each dataset.
    """

    datasets: tuple[Dataset, ...]
    spec: ModelSpec
    regimes: tuple[WallRegime, ...]
    local: np.ndarray
    either: np.ndarray
    wall_law: bool
    particles: list[str]
    particle_index: np.ndarray
    design: GroupDesign
    modes: tuple[str, str]
    sampled_walls: tuple[str, ...]
    rings: tuple[np.ndarray, ...]
    layout: np.ndarray

    @property
    def names(self) -> list[str]:
        """Dataset names, in order."""
        return [ds.name for ds in self.datasets]

    @property
    def ring_labels(self) -> list[str]:
        """``{dataset}/{i}`` of every likelihood ring (the ``ring`` dim)."""
        pairs = zip(self.datasets, self.rings, strict=True)
        return [f"{ds.name}/{i}" for ds, r in pairs for i in range(r.size)]

    def only(self, j: int) -> FitProblem:
        """Return the problem of dataset ``j`` alone, its wall regime as resolved among all.

        The spec and the wall law stay those of the whole fit, so a quantity of dataset
        ``j`` computed on this problem is the one the whole fit computes.
        """
        ds, keep = self.datasets[j], slice(j, j + 1)
        return dataclasses.replace(
            self, datasets=(ds,), regimes=self.regimes[keep], local=self.local[keep],
            either=self.either[keep], particles=[ds.particle], particle_index=np.zeros(1, int),
            design=GroupDesign.of((ds,), [ds.particle]), rings=self.rings[keep],
            layout=self.layout[keep],
        )  # fmt: skip

    def kernel_inputs(self, rows: Sequence[int] | None = None):
        """Constant inputs of :func:`bayes_rheo.forward.kernel.log_speed_batch`.

        Parameters
        ----------
        rows : sequence of int, optional
            Datasets to solve, by index, in order (one may repeat, as the latent regime
            of a wall that may yield does); all of them by default.

        Returns
        -------
        layout : ndarray, shape (D, 8)
        offsets : ndarray of int64, shape (D + 1,)
        r_eval : ndarray, shape (M,)
            The rings strictly inside each cell, datasets concatenated.
        """
        rows = list(range(len(self.datasets))) if rows is None else list(rows)
        rings = [self.rings[j] for j in rows]
        offsets = np.concatenate([[0], np.cumsum([r.size for r in rings])]).astype(np.int64)
        return kernel.constant_inputs(self.layout[rows], offsets, np.concatenate(rings))

    def flow_parameters(self, post: xr.Dataset) -> np.ndarray:
        """Return the kernel's parameter matrix of every posterior draw.

        Parameters
        ----------
        post : xarray.Dataset
            Posterior (dims ``chain, draw``, and ``dataset`` / ``particle``). A wall
            fluidity the spec does not sample comes from
            :func:`bayes_rheo.problem.observation.unsampled_wall_fluidity`.

        Returns
        -------
        ndarray, shape (chain, draw, dataset, NPAR)
            Columns in the order of :data:`bayes_rheo.forward.params.FLOW_PARAMS`.
        """

        def per_dataset(name):
            values = post[name].sel(dataset=self.names)
            return values.transpose("chain", "draw", "dataset").to_numpy()

        def per_particle(name):
            values = post[name].sel(particle=[ds.particle for ds in self.datasets])
            return values.transpose("chain", "draw", "particle").to_numpy()

        shape = (post.sizes["chain"], post.sizes["draw"], len(self.datasets))
        columns = {name: per_dataset(name) for name in STRESS_PARAMS}
        columns |= {"mu_s": per_particle("mu_s"), "b": per_particle("b")}
        columns["A"] = per_particle("A") if "A" in post else np.ones(shape)
        columns["nu"] = per_particle("nu") if "nu" in post else np.full(shape, FIXED_EXPONENT)
        for key in ("g_i", "g_o"):
            if key in self.sampled_walls:
                columns[key] = per_dataset(key)
            else:
                values = [unsampled_wall_fluidity(ds, self.spec, key) for ds in self.datasets]
                columns[key] = np.broadcast_to(np.array(values), shape)
        return np.stack([columns[name] for name in FLOW_PARAMS], axis=-1)

    def posterior_log_speed(self, post: xr.Dataset) -> np.ndarray:
        """Return the forward model's ``log v`` at every ring for every posterior draw.

        Returns
        -------
        ndarray, shape (chain, draw, ring)
        """
        params = self.flow_parameters(post)
        layout, offsets, r_eval = self.kernel_inputs()
        flat = params.reshape(-1, *params.shape[2:])
        out = np.empty((flat.shape[0], r_eval.size))
        for i in range(flat.shape[0]):
            out[i] = kernel.log_speed_batch(flat[i], layout, offsets, r_eval)[0]
        return out.reshape(*params.shape[:2], r_eval.size)


def resolve(
    datasets: Sequence[Dataset], spec: ModelSpec, walls: Mapping[str, str] | None = None
) -> FitProblem:
    """Check ``datasets`` against each other and resolve ``spec`` on them, once.

    Parameters
    ----------
    datasets : sequence of Dataset
        Datasets; those with the same ``particle`` share ``mu_s``, ``A``, ``b``.
    spec : ModelSpec
        The model spec.
    walls : mapping of str to str, optional
        Inner wall regimes set by dataset name, ``"local"`` or ``"latent"``, in place
        of what the spec's boundary mode makes of them (a configuration whose evidence
        is weighed against another's).

    Returns
    -------
    FitProblem

    Raises
    ------
    OptionError
        Without datasets.
    DatasetError
        Where dataset names repeat or the datasets of one particle type disagree on its
        grains (``d``, ``rho``, ``material``, ``shape``).
    """
    datasets = tuple(datasets)
    _check_datasets(datasets)
    regimes = inner_wall_regimes(datasets, spec)
    if walls:
        regimes = _set_regimes(regimes, walls)
    local = np.array([w.may_be_local for w in regimes]) & spec.nonlocal_rheology
    either = np.array([w.regime == "either" for w in regimes]) & local
    particles = sorted({ds.particle for ds in datasets})
    inner, outer = wall_modes(spec)
    layout = [
        kernel.layout(
            R_i=ds.R_i, R_o=ds.R_o, d=ds.d, rho=ds.rho,
            n=Grid.default(ds.R_i, ds.R_o, ds.d, spec.solver.cells_per_grain).n,
            inner=inner, outer=outer, rheology=spec.rheology, exponent=spec.exponent,
        )
        for ds in datasets
    ]  # fmt: skip
    return FitProblem(
        datasets=datasets,
        spec=spec,
        regimes=regimes,
        local=local,
        either=either,
        wall_law=bool(local.any()) and wall_law_enters(spec, [w.regime for w in regimes]),
        particles=particles,
        particle_index=np.array([particles.index(ds.particle) for ds in datasets]),
        design=GroupDesign.of(datasets, particles),
        modes=(inner, outer),
        sampled_walls=sampled_walls(spec),
        rings=tuple(ds.r[ring_mask(ds)] for ds in datasets),
        layout=np.array(layout),
    )


def _set_regimes(regimes: tuple[WallRegime, ...], walls: Mapping[str, str]):
    names = {w.dataset for w in regimes}
    for name, regime in walls.items():
        if name not in names:
            raise OptionError(f"walls: no dataset {name!r} (datasets: {', '.join(sorted(names))})")
        if regime not in ("local", "latent"):
            raise OptionError(f"walls: {name} = {regime!r}, expected 'local' or 'latent'")
    return tuple(
        dataclasses.replace(w, regime=walls[w.dataset], reason=f"set {walls[w.dataset]}")
        if w.dataset in walls
        else w
        for w in regimes
    )


def _check_datasets(datasets: Sequence[Dataset]) -> None:
    """Check names are unique and the datasets of one particle type agree on its grains."""
    if not datasets:
        raise OptionError("a fit needs at least one dataset")
    names = [ds.name for ds in datasets]
    if len(set(names)) != len(names):
        raise DatasetError(
            [
                Problem(
                    ds.path / "meta.toml", "dataset", f"dataset names must be unique, got {names}"
                )
                for ds in datasets
                if names.count(ds.name) > 1
            ]
        )
    for p in sorted({ds.particle for ds in datasets}):
        members = [ds for ds in datasets if ds.particle == p]
        for key in ("d", "rho", "material", "shape"):
            values = {repr(getattr(ds, key)) for ds in members}
            if len(values) > 1:
                raise data_error(
                    members[0].path / "meta.toml",
                    key,
                    f"datasets of particle {p!r} disagree on {key}: "
                    + ", ".join(f"{ds.name}={getattr(ds, key)}" for ds in members),
                )
