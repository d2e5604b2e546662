"""Figures and ``bayes-rheo plot``, on a result made of prior draws (no sampling)."""

import json

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pymc as pm
import pytest
import xarray as xr

from bayes_rheo import __version__, plots
from bayes_rheo.cli import FIGURE_NAMES, main
from bayes_rheo.inference.fit import prior_group
from bayes_rheo.inference.model import build_model
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.results import data_hash, save
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve
from bayes_rheo.simulate import DEFAULT_SPEC

matplotlib.use("Agg")
DATA = DEFAULT_SPEC.parent
NAMES = ["acrylic-circle-10kPa", "acrylic-pentagon-10kPa", "vi4-0.58kPa"]
FLOW = ["mu_s", "A", "b", "nu", "P", "S0", "tau0", "r0", "g_i", "g_o", "v_floor", "log_v_extra_sd"]


def prior_result(spec, names=NAMES):
    """A result whose posterior is prior draws, with the attrs a fit writes."""
    datasets = load_datasets([DATA / n for n in names])
    model = build_model(resolve(datasets, spec))
    with model:
        flow = [n for n in FLOW if n in model.named_vars]
        prior = pm.sample_prior_predictive(
            draws=40, var_names=flow, random_seed=2, compile_kwargs={"mode": "FAST_COMPILE"}
        )
    post = prior["prior"].to_dataset()
    # mu_s and A near the generating values, so the forward solves look like a posterior's
    rng = np.random.default_rng(0)
    for name, spread in (("mu_s", 0.03), ("A", 0.05)):
        if name not in post:
            continue
        truth = {ds.particle: ds.truth[name] for ds in datasets}
        centre = xr.DataArray([truth[str(p)] for p in post["particle"].values], dims="particle")
        noise = rng.standard_normal(post[name].shape)
        post[name] = centre * np.exp(spread * post[name].copy(data=noise))
    dt = xr.DataTree.from_dict({"posterior": post, "prior": prior_group(model, seed=0, draws=200)})
    dt.attrs.update(
        bayes_rheo_version=__version__,
        model_spec=spec.model_dump_json(),
        model_name=spec.name,
        data_hash=data_hash(datasets),
        datasets=json.dumps(
            {
                ds.name: {f: (ds.path / f).read_text() for f in ("meta.toml", "profiles.csv")}
                for ds in datasets
            }
        ),
        seed=0,
        wall_time_s=0.0,
    )
    return dt, datasets


@pytest.fixture(scope="module")
def result():
    return prior_result(load_spec())


def test_figure_names_agree():
    assert tuple(plots.FIGURES) == FIGURE_NAMES


def test_every_figure_draws_its_data(result):
    dt, datasets = result
    assert set(dt["prior"].data_vars) == {"mu_s", "A", "b"}
    figs = plots.figures(dt, datasets, n_draws=10)
    assert list(figs) == list(plots.FIGURES)
    per_dataset = {"speed", "shear_rate", "cooperative_length"}
    for name, fig in figs.items():
        axes = [ax for ax in fig.axes if ax.get_visible()]
        if name in per_dataset:
            assert [ax.get_title() for ax in axes[: len(datasets)]] == NAMES, name
        for ax in axes:
            assert ax.lines or ax.collections or ax.patches, (name, ax.get_title())
        plt.close(fig)
    # the data points of v(r) are the dataset's speeds
    fig = plots.speed(dt, datasets[:1], fields=None)
    ys = [line.get_ydata() for line in fig.axes[0].lines if len(line.get_ydata()) == 40]
    assert any(np.allclose(y, datasets[0].v) for y in ys)
    plt.close(fig)


def test_panels_show_their_own_dataset(result):
    """The kinematic xi^2 line in each panel is that dataset's, and F(phi) says who is who."""
    from bayes_rheo.analysis import kinematics as km

    dt, datasets = result
    fig = plots.cooperative_length(dt, datasets)
    for ax, ds in zip(fig.axes, datasets, strict=True):
        kin = km.kinematic_length(ds)
        (line,) = [ln for ln in ax.lines if ln.get_label() == "kinematic"]
        np.testing.assert_array_equal(line.get_xdata(), kin.mu)
        shown = np.isfinite(line.get_ydata())
        np.testing.assert_allclose(line.get_ydata()[shown], kin.xi2[shown] / ds.d**2)
    fig = plots.fluidity_function(dt, datasets, fields=plots._fields(dt, datasets, None, 5))
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert labels == NAMES
    plt.close("all")


def test_a_dataset_the_kinematics_cannot_use_is_named_not_fatal(result):
    import dataclasses

    dt, datasets = result
    one_stress = dataclasses.replace(datasets[0], tau_o=None, tau_o_se=None)
    mixed = [one_stress, *datasets[1:]]
    fig = plots.fluidity_function(dt, mixed, fields=plots._fields(dt, mixed, None, 5))
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert any("acrylic-circle-10kPa" in t and "two shear stresses" in t for t in texts)
    assert fig.axes[0].get_legend_handles_labels()[1] == NAMES[1:]
    plt.close("all")


def test_unknown_figure_is_rejected(result):
    dt, datasets = result
    with pytest.raises(ValueError, match="unknown figure 'velocity'.*speed"):
        plots.figures(dt, datasets, names=["velocity"])


def test_cli_plot_writes_png_and_pdf(result, tmp_path, capsys):
    dt, _ = result
    path = save(dt, tmp_path / "prior.nc")
    code = main(["plot", str(path), "--only", "forest", "pair", "--pdf", "--draws", "5"])
    assert code == 0
    folder = tmp_path / "prior-figures"
    assert sorted(p.name for p in folder.iterdir()) == [
        "forest.pdf",
        "forest.png",
        "pair.pdf",
        "pair.png",
    ]
    assert (folder / "forest.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (folder / "pair.pdf").read_bytes()[:5] == b"%PDF-"
    assert "wrote" in capsys.readouterr().out
    out = tmp_path / "figs"
    assert main(["plot", str(path), "--out", str(out), "--only", "speed", "--draws", "5"]) == 0
    assert [p.name for p in out.iterdir()] == ["speed.png"]


def test_cli_plot_bad_input(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "missing.nc")]) == 1
    assert "no such result file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["plot", str(tmp_path / "x.nc"), "--only", "velocity"])
    assert "invalid choice: 'velocity'" in capsys.readouterr().err


def test_local_rheology_result_gets_the_figures_it_supports():
    from bayes_rheo.io.spec import MODELS

    dt, datasets = prior_result(load_spec(MODELS / "local.toml"), names=NAMES[:1])
    assert "A" not in dt["posterior"]
    figs = plots.figures(dt, datasets, n_draws=5)
    assert set(figs) == set(plots.FIGURES) - plots.NEEDS_A
    assert [ax.get_title() for ax in figs["forest"].axes] == ["$\\mu_s$", "$b$"]
    with pytest.raises(ValueError, match="'pair' needs A"):
        plots.figures(dt, datasets, names=["pair"])
    plt.close("all")


def test_a_result_without_a_prior_group_says_so_for_the_prior_figure(result):
    dt, datasets = result
    old = xr.DataTree.from_dict({"posterior": dt["posterior"].to_dataset()})
    old.attrs.update(dt.attrs)
    assert "prior_posterior" not in plots.figures(old, datasets, n_draws=5, names=None)
    with pytest.raises(ValueError, match="no prior group"):
        plots.figures(old, datasets, names=["prior_posterior"])
    plt.close("all")


def test_cli_plot_names_the_result_that_lacks_a_figures_input(result, tmp_path, capsys):
    dt, _ = result
    old = xr.DataTree.from_dict({"posterior": dt["posterior"].to_dataset()})
    old.attrs.update(dt.attrs)
    path = save(old, tmp_path / "old.nc")
    assert main(["plot", str(path), "--only", "prior_posterior"]) == 1
    err = capsys.readouterr().err
    assert f"bayes-rheo plot: {path}: this result has no prior group" in err


def test_derived_xi_uses_each_draws_exponent():
    from bayes_rheo.analysis.derived import posterior_fields
    from bayes_rheo.forward import physics as ph

    dt, datasets = prior_result(load_spec("free_exponent"), names=["acrylic-circle-10kPa"])
    ds = datasets[0]
    fields = posterior_fields(dt, datasets, n_draws=6)[ds.name]
    post = dt["posterior"].to_dataset().stack(sample=("chain", "draw"))
    nu = post["nu"].sel(particle=ds.particle).values[fields.sample.values]
    assert np.ptp(nu) > 0.05 and np.all(np.abs(nu - 0.5) > 1e-3)  # the draws' own nu
    mu_s = post["mu_s"].sel(particle=ds.particle).values[fields.sample.values]
    A = post["A"].sel(particle=ds.particle).values[fields.sample.values]
    mu = fields["mu"].values
    for k in range(nu.size):
        expected = ph.cooperative_length(mu[k], mu_s=mu_s[k], A=A[k], d=ds.d, nu=nu[k])
        np.testing.assert_allclose(fields["xi"].values[k], expected, rtol=1e-12)
        assert not np.allclose(
            fields["xi"].values[k], ph.cooperative_length(mu[k], mu_s=mu_s[k], A=A[k], d=ds.d)
        )
