"""The PyMC model: prior predictive, gradients, failure handling, specs, CLI end to end."""

import numpy as np
import pymc as pm
import pytest
import xarray as xr
from reference import AS_WRITTEN

from bayes_rheo.forward import kernel
from bayes_rheo.forward import physics as ph
from bayes_rheo.inference.model import build_model
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import (
    DEFAULT_MODEL,
    MODELS,
    load_spec,
    parse_spec,
)
from bayes_rheo.problem import resolve

# the model's functions here are compiled as written (Python implementations, no rewrites:
# the values are the same, and the kernel runs natively either way); the sampler's numba
# build is the fits' to test
FAST = {"mode": AS_WRITTEN}


@pytest.fixture(scope="module")
def ellipses():
    return load_datasets(
        [BUNDLED_DATA / "acrylic-ellipse-10kPa", BUNDLED_DATA / "acrylic-ellipse-7.5kPa"]
    )


@pytest.fixture(scope="module")
def spec():
    return load_spec(MODELS / "unpooled.toml")  # one particle type: no hierarchy


@pytest.fixture(scope="module")
def model(ellipses, spec):
    return build_model(resolve(ellipses, spec))


def test_prior_predictive_is_finite_and_physical(model, ellipses):
    with model:
        prior = pm.sample_prior_predictive(draws=200, random_seed=3, compile_kwargs=FAST)
    v = prior["prior"]["v_model"].values.reshape(200, -1)
    assert np.all(np.isfinite(v)) and np.all(v > 0)
    first = [i for i, label in enumerate(model.coords["ring"]) if label.endswith("/0")]
    v_wall = v[:, first]
    U = ellipses[0].wall_speed
    # grains at the inner wall: typically near the wall speed, never absurdly fast or frozen
    assert U / 100 < np.median(v_wall) < 10 * U
    # (the prior does not encode rate control: ~10% of draws outrun the wall 100-fold)
    assert np.mean(v_wall < 100 * U) > 0.8 and np.mean(v_wall > 1e-9) > 0.99
    log_v = prior["prior_predictive"]["log_v"].values.reshape(200, -1)
    assert np.all(np.isfinite(log_v))
    # the prior is wide enough: its 90% interval covers almost every observation
    lo, hi = np.quantile(log_v, [0.05, 0.95], axis=0)
    observed = prior["observed_data"]["log_v"].values
    assert np.mean((observed > lo) & (observed < hi)) > 0.9
    mu = prior["prior"]["S0"].values / prior["prior"]["P"].values
    assert np.all((mu > 0.05) & (mu < 1.5))
    assert np.all(prior["prior_predictive"]["P_obs"].values > 0)


def test_logp_gradient_matches_finite_differences(model):
    # python mode: compiles in seconds; the numba kernel is checked in test_ops
    logp = model.compile_logp(mode=AS_WRITTEN)
    dlogp = model.compile_dlogp(mode=AS_WRITTEN)
    rng = np.random.default_rng(0)
    point = {
        k: v + 0.3 * rng.standard_normal(np.shape(v)) for k, v in model.initial_point().items()
    }
    names = list(point)
    flat = np.concatenate([np.ravel(point[k]) for k in names])
    sizes = [np.size(point[k]) for k in names]

    def unflat(x):
        out, i = {}, 0
        for k, n in zip(names, sizes, strict=True):
            out[k] = x[i : i + n].reshape(np.shape(point[k]))
            i += n
        return out

    grad = dlogp(point)
    eps = 1e-6
    for _ in range(6):
        direction = rng.standard_normal(flat.size)
        direction /= np.linalg.norm(direction)
        fd = (logp(unflat(flat + eps * direction)) - logp(unflat(flat - eps * direction))) / (
            2 * eps
        )
        assert grad @ direction == pytest.approx(fd, rel=1e-4, abs=1e-3)


def test_failed_solve_is_a_rejected_point_not_nan(model):
    logp = model.compile_logp(mode=AS_WRITTEN)
    point = model.initial_point()
    point["g_i_d_over_U_z"] = np.full_like(
        point["g_i_d_over_U_z"], 1e3
    )  # g_i overflows: the solve fails
    assert logp(point) == -np.inf


@pytest.mark.parametrize("inner, rheology", [("zero_flux", "cooperative"), ("latent", "local")])
def test_other_boundary_modes_and_local_rheology_build(ellipses, inner, rheology):
    text = DEFAULT_MODEL.read_text()
    text = text.replace('inner = "auto"', f'inner = "{inner}"').replace(
        'rheology = "cooperative"', f'rheology = "{rheology}"'
    )
    m = build_model(resolve(ellipses, parse_spec(text)))
    assert np.isfinite(m.compile_logp(mode=AS_WRITTEN)(m.initial_point()))
    assert ("A" in m.named_vars) == (rheology == "cooperative")
    # a wall fluidity the forward model does not use is not a parameter
    sampled = {"g_i": inner == "latent" and rheology == "cooperative"}
    sampled["g_o"] = rheology == "cooperative"
    for key, expected in sampled.items():
        assert (key in m.named_vars) == expected
        assert (f"{key}_d_over_U" in m.named_vars) == expected


def test_a_gradient_model_is_the_gradient_solve_and_its_gradient_the_finite_differences(
    ellipses,
):
    # the wiring of the gradient rheology: the kernel's layout code, A sampled per type, the
    # walls' fluidities as the field equation's conditions; v against the numpy solve
    from bayes_rheo.analysis.derived import solve_draw
    from bayes_rheo.forward.grid import Grid
    from bayes_rheo.forward.params import FlowParams

    spec = load_spec("gradient")
    problem = resolve(ellipses, spec)
    m = build_model(problem)
    assert {"A", "g_o"} <= set(m.named_vars) and "nu" not in m.named_vars
    assert np.all(problem.layout[:, 7] == kernel.GRADIENT)
    point = m.initial_point()
    names = [*kernel.PARAMS[:-1], "v_model"]
    values = dict(
        zip(
            names,
            m.compile_fn(
                [m[n] for n in names],
                mode=AS_WRITTEN,
                inputs=m.value_vars,
                on_unused_input="ignore",
            )(point),
            strict=True,
        )
    )
    rings = np.cumsum([0, *(len(r) for r in problem.rings)])
    for k, ds in enumerate(ellipses):
        on_p = problem.particle_index[k]
        params = FlowParams(
            **{n: values[n][on_p] if n in ("mu_s", "A", "b") else values[n][k]
               for n in kernel.PARAMS[:-1]}, nu=0.5,
        )  # fmt: skip
        grid = Grid.default(ds.R_i, ds.R_o, ds.d, spec.solver.cells_per_grain)
        v = solve_draw(ds, grid, params, spec).speed_at(problem.rings[k])
        np.testing.assert_allclose(values["v_model"][rings[k] : rings[k + 1]], v, rtol=1e-9)
    logp, dlogp = m.compile_logp(mode=AS_WRITTEN), m.compile_dlogp(mode=AS_WRITTEN)
    flat = {k: np.asarray(v, dtype=float) for k, v in point.items()}
    grad = dlogp(flat)
    rng = np.random.default_rng(1)
    keys = list(flat)
    sizes = [flat[k].size for k in keys]
    for _ in range(3):
        direction = rng.standard_normal(sum(sizes))
        direction /= np.linalg.norm(direction)
        parts = np.split(direction, np.cumsum(sizes)[:-1])
        step = {k: p.reshape(flat[k].shape) for k, p in zip(keys, parts, strict=True)}
        up = logp({k: flat[k] + 1e-6 * step[k] for k in keys})
        down = logp({k: flat[k] - 1e-6 * step[k] for k in keys})
        assert grad @ direction == pytest.approx((up - down) / 2e-6, rel=1e-4, abs=1e-3)


def test_a_free_exponent_model_is_the_reference_graphs_with_nu_per_type(bundled):
    # the wiring of nu (one per type, its hierarchy, the kernel's layout code) against
    # the reference graph's logp; the kernel's own Jacobian is test_kernel's
    from reference.graph import graph_log_speed

    spec = load_spec("free_exponent")
    datasets = [ds for ds in bundled if ds.name in ("acrylic-circle-10kPa", "vi3-7.5kPa")]
    problem = resolve(datasets, spec)
    assert set(problem.kernel_inputs()[0][:, 7]) == {kernel.FREE_EXPONENT}
    fused = build_model(problem)
    reference = build_model(problem, log_speed=graph_log_speed)
    assert fused["nu"].type.shape == (2,)  # one nu per particle type, with its hierarchy
    assert {"nu_alpha_z", "nu_population"} <= set(fused.named_vars)
    rng = np.random.default_rng(5)
    start = fused.initial_point()
    point = {k: v + 0.3 * rng.standard_normal(np.shape(v)) for k, v in start.items()}
    logp = fused.compile_logp(mode=AS_WRITTEN)
    value = logp(point)
    assert np.isfinite(value)
    assert value == pytest.approx(reference.compile_logp(mode=AS_WRITTEN)(point), rel=1e-10)
    # nu moves the likelihood, and the gradient along its intercept is the kernel's
    grad = fused.compile_dlogp(mode=AS_WRITTEN)(point)
    names = [v.name for v in fused.value_vars]
    at = sum(int(np.size(point[n])) for n in names[: names.index("nu_alpha_z")])
    eps = 1e-6
    up, down = dict(point), dict(point)
    up["nu_alpha_z"] = point["nu_alpha_z"] + eps
    down["nu_alpha_z"] = point["nu_alpha_z"] - eps
    fd = (logp(up) - logp(down)) / (2 * eps)
    assert abs(fd) > 1e-2
    assert grad[at] == pytest.approx(fd, rel=1e-5)


@pytest.mark.parametrize("structure", ["shape+material", "none"])
def test_a_free_exponents_sampled_cooperative_length_maps_back_to_A_exactly(
    bundled, monkeypatch, structure
):
    # the sampler's xi_ref coordinates are A's shifted along nu (unit Jacobian): A, nu
    # and the log density at a point are the unshifted model's at the shifted point
    from bayes_rheo.inference import model as model_module

    spec = load_spec("free_exponent")
    spec = spec.model_copy(
        update={"hierarchy": spec.hierarchy.model_copy(update={"A": structure})}
    )
    names = ("acrylic-circle-10kPa", "acrylic-pentagon-10kPa", "vi3-7.5kPa")
    problem = resolve([ds for ds in bundled if ds.name in names], spec)
    shifted = build_model(problem)
    with monkeypatch.context() as m:
        m.setattr(model_module, "_along_the_exponent", lambda *args: {})
        plain = build_model(problem)

    def values(model, at, names):
        outs = model.replace_rvs_by_values([model[n] for n in names])
        fn = model.compile_fn(outs, inputs=model.value_vars, point_fn=True,
                              on_unused_input="ignore", **FAST)  # fmt: skip
        return fn(at)

    rng = np.random.default_rng(3)
    point = {
        k: v + 0.4 * rng.standard_normal(np.shape(v)) for k, v in shifted.initial_point().items()
    }
    L, pri = np.log(model_module.DELTA_REF), spec.priors
    mapped = dict(point)  # A's own coordinates, under the sampled ones' names
    if structure == "none":
        (nu,) = values(shifted, point, ["nu"])
        mapped["xi_ref_z"] = point["xi_ref_z"] + L * (nu - pri.nu.median) / pri.A.sigma
    else:
        nu_alpha = pri.nu.median * np.exp(pri.nu.sigma * point["nu_alpha_z"])
        mapped["xi_ref_alpha_z"] = (
            point["xi_ref_alpha_z"] + L * (nu_alpha - pri.nu.median) / pri.A.sigma
        )
        ratio = pri.group_scale.nu / pri.group_scale.A  # c_nu / c_A: one InvGamma shape
        for group in ("shape", "material"):
            t = point[f"nu_{group}_t"]
            mapped[f"xi_ref_{group}_t"] = point[f"xi_ref_{group}_t"] + L * nu_alpha * ratio * t
    outs = ["A", "nu", "mu_s", "b"]
    for a, b in zip(values(shifted, point, outs), values(plain, mapped, outs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13)
    logp = shifted.compile_logp(**FAST)(point)
    assert np.isfinite(logp)
    assert logp == pytest.approx(plain.compile_logp(**FAST)(mapped), rel=1e-12)
    if structure != "none":
        # along nu's intercept at fixed xi_ref coordinates, A_pop DELTA_REF^-nu_pop stays
        moved = dict(point, nu_alpha_z=point["nu_alpha_z"] + 0.7)
        names = ["A_population", "nu_population"]
        (A0, nu0), (A1, nu1) = values(shifted, point, names), values(shifted, moved, names)
        assert nu1 != pytest.approx(nu0)
        assert np.log(A1) - L * nu1 == pytest.approx(np.log(A0) - L * nu0, abs=1e-12)


def test_fixed_boundary_takes_wall_fluidity_from_data(ellipses):
    text = DEFAULT_MODEL.read_text().replace('inner = "auto"', 'inner = "fixed"')
    m = build_model(resolve(ellipses, parse_spec(text)))
    assert np.isfinite(m.compile_logp(mode=AS_WRITTEN)(m.initial_point()))
    assert "g_i" not in m.named_vars and "g_o" in m.named_vars
    vi4 = load_datasets([BUNDLED_DATA / "vi4-0.58kPa"])
    with pytest.raises(ValueError, match=r"meta.toml.*tau_i"):
        build_model(resolve(vi4, parse_spec(text)))


def test_derived_fields_from_a_result(small_fit):
    from bayes_rheo.analysis.derived import posterior_fields
    from bayes_rheo.io.results import StoredResult, load

    result = small_fit.path
    dt = load(result)
    datasets = StoredResult(dt).datasets
    assert [ds.name for ds in datasets] == ["acrylic-circle-10kPa", "vi4-0.58kPa"]
    fields = posterior_fields(dt, datasets, n_draws=10)["acrylic-circle-10kPa"]
    assert fields.sizes["sample"] == 10
    v, gd, mu, g = (fields[k].values for k in ("v", "gammadot", "mu", "g"))
    np.testing.assert_allclose(gd, mu * g)
    assert np.all(v[:, :-1] > 0) and np.all(v[:, -1] == 0)
    # the same draws through the numpy physics give the model's own v at the rings
    # (v_model is not stored by fit; the model recomputes it from the draws)
    assert "v_model" not in dt["posterior"]
    m = build_model(resolve(datasets, StoredResult(dt).spec))
    v_model = pm.compute_deterministics(
        dt["posterior"].to_dataset(),
        var_names=["v_model"],
        model=m,
        progressbar=False,
        compile_kwargs=FAST,
    )["v_model"]
    circle = [r for r in v_model["ring"].values if r.startswith(f"{datasets[0].name}/")]
    v_model = v_model.sel(ring=circle).stack(sample=("chain", "draw")).values.T
    np.testing.assert_allclose(fields["v_rings"].values, v_model[fields.sample.values], rtol=1e-8)


def _wall_values(m, point):
    names = ["g_i", "S0", "P", "mu_s", "b", "wall_inertial_number"]
    outs = m.replace_rvs_by_values([m[n] for n in names])
    fn = m.compile_fn(outs, inputs=m.value_vars, point_fn=True, on_unused_input="ignore", **FAST)
    return (np.asarray(v) for v in fn(point))


def test_local_inner_wall_is_the_local_fluidity_at_the_wall(ellipses):
    spec = parse_spec(DEFAULT_MODEL.read_text().replace('inner = "auto"', 'inner = "local"'))
    m = build_model(resolve(ellipses, spec))
    assert "g_i_d_over_U_z" not in m.named_vars and "wall_ratio_z" not in m.named_vars
    point = m.initial_point()
    point["wall_inertial_number_z"] = np.array([0.7, -1.2])
    assert np.isfinite(m.compile_logp(mode=AS_WRITTEN)(point))
    g_i, S0, P, mu_s, b, I_w = _wall_values(m, point)
    k = [sorted({ds.particle for ds in ellipses}).index(ds.particle) for ds in ellipses]
    for j, ds in enumerate(ellipses):
        mu_w = S0[j] / P[j]
        # mu(I) at the wall: mu_w = mu_s + b I_w, and g_i is the local fluidity there
        assert mu_w == pytest.approx(mu_s[k[j]] + b[k[j]] * I_w[j], rel=1e-12)
        T = ph.microscopic_time(ds.d, ds.rho, P[j])
        g_loc = ph.local_fluidity(mu_w, mu_s=mu_s[k[j]], b=b[k[j]], T=T)
        assert g_i[j] == pytest.approx(float(g_loc), rel=1e-10)


LAW = """
[priors.wall_fluidity]
local_probability = 0.3
local_sd = 0.1
shape = 2.0
rate = 0.5
why = "test"
"""


def test_a_wall_past_yield_sits_at_a_fraction_of_its_local_fluidity(ellipses):
    from scipy import stats

    spec = parse_spec(DEFAULT_MODEL.read_text() + LAW)
    past_yield = {ds.name: "local" for ds in ellipses}  # as the rule calls a wall past yield
    m = build_model(resolve(ellipses, spec, walls=past_yield))
    point = m.initial_point()
    point["wall_inertial_number_z"] = np.array([0.7, -1.2])
    point["wall_b_log"] = np.log([2.5, 0.9])  # b is at its prior median, 1: s = log 2.5, log 0.9
    names = ["g_i", "S0", "P", "mu_s", "b", "wall_inertial_number", "wall_fluidity_fraction",
             "wall_local_probability"]  # fmt: skip
    outs = m.replace_rvs_by_values([m[n] for n in names])
    fn = m.compile_fn(outs, inputs=m.value_vars, point_fn=True, on_unused_input="ignore", **FAST)
    g_i, S0, P, mu_s, b, I_w, f, p_local = (np.asarray(v) for v in fn(point))
    assert b == pytest.approx(1.0)
    np.testing.assert_allclose(f, [1 / 2.5, 1 / 0.9], rtol=1e-12)
    for j, ds in enumerate(ellipses):
        mu_w = S0[j] / P[j]
        # the wall's stress is the local rheology's with b / f: g_i = f g_loc(mu_w)
        assert mu_w == pytest.approx(mu_s[0] + b[0] / f[j] * I_w[j], rel=1e-12)
        T = ph.microscopic_time(ds.d, ds.rho, P[j])
        g_loc = ph.local_fluidity(mu_w, mu_s=mu_s[0], b=b[0], T=T)
        assert g_i[j] == pytest.approx(f[j] * float(g_loc), rel=1e-10)
    # the prior of s = -log f: local (Normal(0, 0.1)) with probability 0.3, else Gamma(2, 0.5)
    s = -np.log(f)
    local = 0.3 * stats.norm(0, 0.1).pdf(s)
    slab = 0.7 * stats.gamma(2.0, scale=2.0).pdf(s)
    np.testing.assert_allclose(p_local, local / (local + slab), rtol=1e-10)
    assert p_local[1] > 0.999  # f = 1.11: past the local fluidity, only the local part has it
    logp_fn = m.compile_fn(
        m.logp(vars=[m["wall_b_log"]], sum=False), inputs=m.value_vars, point_fn=True,
        on_unused_input="ignore", **FAST,
    )  # fmt: skip
    logp = logp_fn(point)[0]
    np.testing.assert_allclose(logp, np.log(local + slab), rtol=1e-10)
    # its prior draws are the same law: s's CDF, with b at its median (conditioned)
    draws = pm.draw(m["wall_b_log"], draws=4000, givens={m["b_alpha_z"]: 0.0}, random_seed=1)
    s_draws = draws.ravel()

    def cdf(x):
        return 0.3 * stats.norm(0, 0.1).cdf(x) + 0.7 * stats.gamma(2.0, scale=2.0).cdf(x)

    assert stats.kstest(s_draws, cdf).pvalue > 1e-3


def test_a_spec_gives_one_model_of_a_wall_past_yield():
    from bayes_rheo.io.spec import SpecError

    mixture = MODELS.joinpath("wall_mixture.toml").read_text()
    both = (
        DEFAULT_MODEL.read_text()
        + LAW
        + mixture.split("[priors.wall_offset]")[1].join(["[priors.wall_offset]", ""])
    )
    with pytest.raises(SpecError, match="two models of one wall"):
        parse_spec(both)
    # inner = "local" is every wall at its local fluidity: the law's prior is not used
    local = parse_spec(
        DEFAULT_MODEL.read_text().replace('inner = "auto"', 'inner = "local"') + LAW
    )
    ellipses = load_datasets([BUNDLED_DATA / "acrylic-ellipse-10kPa"])
    assert "wall_b_log" not in build_model(resolve(ellipses, local)).named_vars


def _simulated(tmp_path, name):
    from bayes_rheo import simulate

    spec = simulate.load_scenario(BUNDLED_DATA / f"{name}.toml")
    for ds_name, sim in simulate.simulate_all(spec).items():
        sim.write(tmp_path / ds_name)
    return spec, load_datasets(sorted(tmp_path.iterdir()))


def test_auto_inner_wall_tells_creeping_from_flowing_walls(tmp_path, bundled):
    from bayes_rheo.problem.observation import inner_wall_regimes

    spec = parse_spec(DEFAULT_MODEL.read_text())
    assert spec.boundary.inner == "auto"
    regimes = {w.dataset: w for w in inner_wall_regimes(bundled, spec)}
    assert all(w.regime == "latent" for w in regimes.values())  # creeping, rate controlled
    assert "no wall stress" in regimes["vi4-0.58kPa"].reason
    assert all(w.b_needed > 15 for n, w in regimes.items() if n != "vi4-0.58kPa")
    sim, mixed = _simulated(tmp_path / "mixed", "mixed")
    fast = {e["name"] for e in sim["dataset"] if "wall_ratio" in e}
    for w in inner_wall_regimes(mixed, spec):
        assert (w.regime == "local") == (w.dataset in fast), w
    # with the regime's prior (models/wall_mixture.toml) a flowing wall is weighed
    mixture = load_spec("wall_mixture")
    for w in inner_wall_regimes(mixed, mixture):
        assert (w.regime == "either") == (w.dataset in fast), w
    # a mixed design: the model samples each wall in its own coordinates
    m = build_model(resolve(mixed, spec))
    assert list(m.coords["local_wall"]) == sorted(fast)
    assert len(m.coords["latent_wall"]) == len(mixed) - len(fast)
    point = m.initial_point()
    assert np.isfinite(m.compile_logp(mode=AS_WRITTEN)(point))
    g_i, S0, P, mu_s, b, I_w = _wall_values(m, point)
    names = [ds.name for ds in mixed]
    for name in m.coords["local_wall"]:
        j = names.index(name)
        ds = mixed[j]
        k = sorted({d.particle for d in mixed}).index(ds.particle)
        T = ph.microscopic_time(ds.d, ds.rho, P[j])
        g_loc = ph.local_fluidity(S0[j] / P[j], mu_s=mu_s[k], b=b[k], T=T)
        assert g_i[j] == pytest.approx(float(g_loc), rel=1e-10)


def test_a_dataset_alone_is_its_part_of_the_whole_problem(tmp_path):
    _, mixed = _simulated(tmp_path / "mixed", "mixed")
    problem = resolve(mixed, load_spec("wall_mixture"))
    assert problem.either.any() and not problem.either.all()  # both regimes present
    for j, ds in enumerate(mixed):
        alone = problem.only(j)
        assert alone.names == [ds.name] and alone.particles == [ds.particle]
        assert alone.regimes == (problem.regimes[j],)
        assert alone.either.tolist() == [problem.either[j]]
        assert alone.wall_law == problem.wall_law and alone.spec is problem.spec
        assert alone.ring_labels == [r for r in problem.ring_labels if r.startswith(f"{ds.name}/")]
        for mine, whole in zip(alone.kernel_inputs(), problem.kernel_inputs([j]), strict=True):
            np.testing.assert_array_equal(mine, whole)


def test_a_boundary_spec_that_gives_every_wall_the_same_regime_is_the_same_model(
    tmp_path, bundled
):
    from bayes_rheo.problem.observation import same_model_on

    default, latent, local, paper = (
        load_spec(n) for n in ("cooperative", "wall_latent", "wall_local", "paper")
    )
    # the bundled walls all creep: auto is the latent model there, not the local one
    assert same_model_on(bundled, default, latent)
    assert not same_model_on(bundled, default, local)
    assert not same_model_on(bundled, default, paper)
    _, flowing = _simulated(tmp_path / "flowing", "flowing")
    assert same_model_on(flowing, default, local)
    assert not same_model_on(flowing, default, latent)
    # the mixture weighs local against latent: neither model alone where walls flow,
    # the default where they all creep
    mixture = load_spec("wall_mixture")
    assert not same_model_on(flowing, mixture, local)
    assert same_model_on(bundled, mixture, latent)
    # the wall law weighs the walls past yield, which wall_local takes local; it enters
    # no creeping wall
    law = load_spec("wall_law")
    assert not same_model_on(flowing, law, local) and not same_model_on(flowing, law, default)
    assert same_model_on(bundled, law, latent)


def test_a_wall_that_may_yield_is_a_mixture_of_its_two_regimes(tmp_path):
    from scipy.special import logit

    from bayes_rheo.inference.derived_draws import wall_regime_draws
    from bayes_rheo.inference.fit import add_observation_groups
    from bayes_rheo.problem.observation import WALL_DEPENDENT

    _, flowing = _simulated(tmp_path / "flowing", "flowing")
    pair = [ds for ds in flowing if ds.particle == "nylon-pentagon"]
    spec = load_spec("wall_mixture")
    m = build_model(resolve(pair, spec))
    assert list(m.coords["either_wall"]) == [ds.name for ds in pair]
    point = m.initial_point()
    point["wall_offset"] = np.array([0.08, -0.05])
    point["wall_inertial_number_z"] = np.array([0.3, -0.2])
    names = ["v_floor", "log_v_extra_sd", "P", "S0", "tau0", "r0", "phi0", "phi_i", "mu_s",
             "A", "b", "g_i", "g_o", "S0_latent", "g_i_latent", "wall_local_log_odds"]  # fmt: skip
    outs = m.replace_rvs_by_values([m[n] for n in names] + [m.potentials[0]])
    fn = m.compile_fn(outs, inputs=m.value_vars, point_fn=True, on_unused_input="ignore", **FAST)
    *values, potential = fn(point)
    values = dict(zip(names, (np.asarray(v) for v in values), strict=True))

    def log_lik(S0, g_i):
        # the post-processing's numpy likelihood, summed per dataset over what the wall sets
        per_type = ("particle",)
        dims = {"mu_s": per_type, "A": per_type, "b": per_type,
                "wall_local_log_odds": ("either_wall",)}  # fmt: skip
        data = {
            n: (("chain", "draw", *dims.get(n, ("dataset",))), v[None, None])
            for n, v in values.items()
            if n not in ("S0_latent", "g_i_latent")
        }
        data["S0"], data["g_i"] = (("chain", "draw", "dataset"), S0[None, None]), (
            ("chain", "draw", "dataset"), g_i[None, None])  # fmt: skip
        coords = {"dataset": [ds.name for ds in pair], "particle": ["nylon-pentagon"]}
        dt = xr.DataTree.from_dict({"posterior": xr.Dataset(data, coords=coords)})
        add_observation_groups(dt, resolve(pair, spec), posterior_predictive=False)
        ll = dt["log_likelihood"].to_dataset()
        out = np.zeros(len(pair))
        for name in WALL_DEPENDENT:
            if name not in ll:
                continue
            da = ll[name]
            for j, ds in enumerate(pair):
                own = [str(x).split("/")[0] == ds.name for x in da[da.dims[-1]].values]
                out[j] += float(da.values[0, 0, own].sum())
        return out

    gap = log_lik(values["S0_latent"], values["g_i_latent"]) - log_lik(values["S0"], values["g_i"])
    pi = spec.priors.wall_offset.local_probability
    np.testing.assert_allclose(values["wall_local_log_odds"], logit(pi) - gap, rtol=1e-8)
    expected = np.logaddexp(np.log(pi), np.log1p(-pi) + gap).sum()
    assert float(potential) == pytest.approx(expected, rel=1e-8)
    # at delta = 0 the two regimes are one wall: the mixture adds nothing
    point["wall_offset"] = np.zeros(2)
    assert float(fn(point)[-1]) == pytest.approx(0.0, abs=1e-9)
    # each draw's regime from its conditional: seeded, prefix-stable, idempotent
    rng = np.random.default_rng(0)
    odds = rng.normal(0.0, 2.0, (2, 400, 2))
    draws = xr.Dataset(
        {
            "wall_local_log_odds": (("chain", "draw", "either_wall"), odds),
            "S0": (("chain", "draw", "dataset"), np.ones((2, 400, 2))),
            "S0_latent": (("chain", "draw", "either_wall"), np.full((2, 400, 2), 2.0)),
        },
        coords={
            "either_wall": list(m.coords["either_wall"]),
            "dataset": list(m.coords["either_wall"]),
        },
    )
    out = wall_regime_draws(draws, seed=3)
    local = out["wall_local"].values
    assert set(np.unique(local)) == {0, 1}
    np.testing.assert_array_equal(out["S0"].values, np.where(local == 1, 1.0, 2.0))
    short = wall_regime_draws(draws.isel(draw=slice(0, 100)), seed=3)
    np.testing.assert_array_equal(short["wall_local"].values, local[:, :100])
    again = wall_regime_draws(draws.assign(S0=out["S0"]), seed=3)
    np.testing.assert_array_equal(again["S0"].values, out["S0"].values)
    p = 1 / (1 + np.exp(-odds))
    assert abs(local.mean() - p.mean()) < 4 * np.sqrt(p.mean() * (1 - p.mean()) / local.size)


def test_inner_wall_regimes_set_per_dataset_replace_the_rules_call(tmp_path):
    from bayes_rheo.errors import OptionError

    _, mixed = _simulated(tmp_path / "mixed", "mixed")
    spec = parse_spec(DEFAULT_MODEL.read_text())
    rule = resolve(mixed, spec)
    local = [w.dataset for w in rule.regimes if w.regime == "local"]
    assert local
    walls = {local[0]: "latent"}
    problem = resolve(mixed, spec, walls=walls)
    regimes = {w.dataset: w for w in problem.regimes}
    assert regimes[local[0]].regime == "latent" and regimes[local[0]].reason == "set latent"
    assert problem.local.sum() == rule.local.sum() - 1
    m = build_model(problem)
    assert local[0] in list(m.coords["latent_wall"])
    with pytest.raises(OptionError, match="walls: no dataset 'nope'"):
        resolve(mixed, spec, walls={"nope": "local"})
    with pytest.raises(OptionError, match="expected 'local' or 'latent'"):
        resolve(mixed, spec, walls={local[0]: "either"})


def test_the_kernels_numpy_calls_have_the_compiled_models_signature(bundled):
    """Posterior and design calls pass the constants as the graph does: one compile."""
    import numba
    from pytensor.graph.traversal import ancestors

    from bayes_rheo.inference.ops import LogSpeedBatch
    from bayes_rheo.problem.operating import run_layout

    problem = resolve(bundled[:2], load_spec())
    model = build_model(problem)
    (node,) = {
        v.owner
        for v in ancestors([model.logp()])
        if v.owner is not None and isinstance(v.owner.op, LogSpeedBatch)
    }
    in_graph = [numba.typeof(x.data) for x in node.inputs[1:]]  # layout, offsets, r_eval
    assert not any(t.mutable for t in in_graph)
    assert [numba.typeof(x) for x in problem.kernel_inputs()] == in_graph
    design = run_layout(bundled[0], problem.spec, 3, bundled[0].r[:2])
    assert [numba.typeof(x) for x in design] == in_graph
